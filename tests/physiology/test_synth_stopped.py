"""A synthetic cohort stopped while it is written is redone by the same command (issue 25,
item 2).

* A real `vdmadrl data synth` process killed with SIGKILL while it writes its ``.vital``
  files leaves no half file under a case's name and the mark of an unfinished cohort; the
  same command then exits 0 and writes the cohort a clean run writes, byte for byte.
* A reader refuses the unfinished folder with one line naming it and saying what to rerun.
* The state that earlier versions left (``cases.csv`` and some ``.vital`` files, no
  ``synth.json``, no mark) no longer blocks `reproduce`: its cohort stage replaces it.
* A full disk while a case file is written leaves no file under the case's name (the
  temporary file is removed) and an error that says the disk is full.
"""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vdmadrl.physiology.synth import PARTIAL_MARK, check_complete, synthesize

SRC = str(Path(__file__).resolve().parents[2] / "src")
SYNTH = ["-m", "vdmadrl.cli", "data", "synth", "--preset", "smoke", "--cases", "8",
         "--jobs", "1", "--seed", "3"]


def _run(out: Path, **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.Popen([sys.executable, *SYNTH, "--out", str(out)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())
            if p.suffix == ".vital" or p.name in ("cases.csv", "trks.csv", "true_patients.parquet")}


def test_a_cohort_killed_mid_write_is_redone_by_the_same_command(tmp_path):
    """The first run is killed (SIGKILL) as soon as its first case file appears, i.e. while
    it writes the batch's case files; the folder then holds the mark, fewer than 8 case
    files and none that is partial (each reads as a whole gzip stream). The same command
    exits 0; the folder holds what a run that was never stopped writes, byte for byte, and
    neither the mark nor a temporary file."""
    import gzip

    out = tmp_path / "killed"
    clean = tmp_path / "clean"
    fresh = _run(clean)  # the run that is never stopped, beside the one that is
    proc = _run(out)
    t0 = time.monotonic()
    while not any(out.glob("*.vital")):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < 120
        time.sleep(0.002)
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    assert (out / PARTIAL_MARK).exists() and not (out / "synth.json").exists()
    written = list(out.glob("*.vital"))
    assert 1 <= len(written) < 8, "the kill came after the last case file"
    for p in written:
        gzip.decompress(p.read_bytes())  # whole files only
    with pytest.raises(ValueError, match=r"not finished .* rerun the command"):
        check_complete(out)

    again = _run(out)
    _, err = again.communicate(timeout=300)
    assert again.returncode == 0, err
    fresh.communicate(timeout=300)
    assert fresh.returncode == 0
    assert _files(out) == _files(clean) and len(list(out.glob("*.vital"))) == 8
    assert not (out / PARTIAL_MARK).exists()
    assert not [p for p in out.iterdir() if p.name.startswith(".")]
    check_complete(out)


def test_a_source_folder_of_an_unfinished_cohort_is_refused(tmp_path):
    """`data prepare` on a folder with the mark fails with one line naming the folder."""
    from typer.testing import CliRunner

    from vdmadrl.cli import app

    (tmp_path / "cases.csv").write_text("caseid\n1\n")
    (tmp_path / PARTIAL_MARK).write_text('{"generator": "vdmadrl.physiology.synth"}\n')
    res = CliRunner().invoke(app, ["data", "prepare", "--source", str(tmp_path),
                                   "--out", str(tmp_path / "d.parquet")])
    assert res.exit_code == 2
    assert res.output.strip().splitlines() == [
        f"error: {tmp_path} holds a synthetic cohort that was not finished ({PARTIAL_MARK} is "
        "there: its run was stopped or is still running); rerun the command that wrote it "
        "(`vdmadrl data synth` or `vdmadrl reproduce`) to redo it"]


def test_the_state_earlier_versions_left_does_not_block_reproduce(tmp_path):
    """``cases.csv`` and two ``.vital`` files without ``synth.json`` (what a kill left before
    the mark existed): `data synth` still refuses it without --overwrite (it could be a copy
    of VitalDB), but `reproduce`'s cohort stage, whose folder it is, replaces it."""
    from vdmadrl.pipeline import synth_stage

    cohort = tmp_path / "cohort" / "general"
    cohort.mkdir(parents=True)
    (cohort / "cases.csv").write_text("caseid\n1\n")
    for cid in (1, 2):
        (cohort / f"{cid}.vital").write_bytes(b"half")
    with pytest.raises(FileExistsError, match="--overwrite"):
        synthesize(cohort, "general", 2, 0, n_jobs=1, caseend_range_s=(4500.0, 7200.0))
    facts = synth_stage(cohort, department="general", n_cases=2, seed=0,
                        caseend_range_s=(4500.0, 7200.0), n_jobs=1)
    assert facts["cases"] == 2 and (cohort / "synth.json").exists()
    assert (cohort / "1.vital").read_bytes() != b"half"


def test_a_full_disk_while_a_case_file_is_written_leaves_no_file(tmp_path, monkeypatch):
    """The case file's temporary file is ``/dev/full`` (the kernel answers every write with
    ENOSPC): the error says the disk is full and names the case file; nothing is left under
    its name nor as a temporary file."""
    import vdmadrl.io as vio
    from vdmadrl.data.vitalfile import write_vital

    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full here")

    def full(path: Path) -> Path:
        link = path.with_name(f".{path.name}.full.tmp")
        link.symlink_to("/dev/full")
        return link

    monkeypatch.setattr(vio, "_temporary_name", full)
    target = tmp_path / "1.vital"
    with pytest.raises(OSError, match=r"no space left on the disk .*1\.vital") as info:
        write_vital(target, {"BIS/BIS": ([0.0, 1.0], [40.0, 41.0])})
    assert info.value.errno == errno.ENOSPC
    assert list(tmp_path.iterdir()) == []
