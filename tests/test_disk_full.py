"""A full disk during training says so, and where (issue 25, item 5).

The checkpoint's temporary file is made a link to ``/dev/full``, whose every write the kernel
answers with ENOSPC, the error a full disk gives: `vdmadrl train` ends with one line
``error: no space left on the disk while writing RUN/checkpoint.pt (... MB free there now);
free some space and rerun ...`` and exit status 2 (not torch's ``RuntimeError: [enforce fail
at inline_container.cc ...]`` and exit 1), leaves no temporary file, and the same command
with ``--resume`` then finishes the run once there is space.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

import vdmadrl.io as vio
from vdmadrl.cli import app
from vdmadrl.marl.train import CHECKPOINT_FILE

pytestmark = pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full here")


def test_a_full_disk_while_a_checkpoint_is_saved_is_one_clear_line(data_and_sim, tmp_path,
                                                                   monkeypatch):
    data, sim, _ = data_and_sim
    real = vio._temporary_name

    def full_for_checkpoints(path: Path) -> Path:
        if path.name != CHECKPOINT_FILE:
            return real(path)
        link = path.with_name(f".{path.name}.full.tmp")
        link.symlink_to("/dev/full")
        return link

    monkeypatch.setattr(vio, "_temporary_name", full_for_checkpoints)
    run = tmp_path / "run"
    args = ["train", "--data", str(data), "--sim", str(sim), "--mixer", "vdn", "--mode",
            "offline", "--preset", "smoke", "--out", str(run), "--set", "offline.n_updates=30",
            "--set", "checkpoint_every=10"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert lines[-1].startswith(f"error: no space left on the disk while writing "
                                f"{run / CHECKPOINT_FILE} ("), lines[-1]
    assert "MB free there now); free some space and rerun the same command" in lines[-1]
    assert sum("error" in line for line in lines) == 1
    assert "enforce fail" not in res.output and "Traceback" not in res.output
    assert not [p for p in run.iterdir() if ".tmp" in p.name]

    monkeypatch.setattr(vio, "_temporary_name", real)
    res = CliRunner().invoke(app, [*args, "--resume"])
    assert res.exit_code == 0, res.output
    assert (run / "model.pt").exists()


def test_a_full_disk_on_a_write_that_names_no_file_is_placed_under_the_output(tmp_path):
    """A plain ``OSError(ENOSPC)`` from an appended log (no file name in it) reaching the
    command is reported as a full disk under the command's output folder, with its free
    space; an error that already names its file, or another error, passes unchanged."""
    import errno

    from vdmadrl.cli import _disk_full_under

    with pytest.raises(OSError, match=rf"^no space left on the disk while writing under "
                                      rf"{tmp_path} \(\d+ MB free there now\); free some") as e:
        with _disk_full_under(tmp_path):
            raise OSError(errno.ENOSPC, "No space left on device")
    assert e.value.errno == errno.ENOSPC
    with pytest.raises(OSError, match=r"while writing /x/metrics\.csv \("):
        with _disk_full_under(tmp_path):
            raise OSError(errno.ENOSPC, "No space left on device", "/x/metrics.csv")
    with pytest.raises(PermissionError, match="denied"):
        with _disk_full_under(tmp_path):
            raise PermissionError(errno.EACCES, "denied")
