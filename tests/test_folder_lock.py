"""One run per output folder (issue 25, item 1), with real processes.

* Two `vdmadrl reproduce` started side by side on one ``--out``: while the first runs, the
  second refuses at once with one line ``error: DIR is in use by another vdmadrl command
  (pid P on HOST, ...)`` and exit status 2, and leaves the folder as it was (no
  ``config.json`` rewritten, no stage run).
* A lock left by a process killed with SIGKILL does not block: the next owner takes the
  folder at once (the stale-lock rule).
* A lock held by a live process blocks :func:`folder_lock` in this process too, naming the
  owner's PID; once the owner ends normally the lock file is gone.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vdmadrl.io import LOCK_FILE, FolderInUse, folder_lock

SRC = str(Path(__file__).resolve().parents[1] / "src")


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _cli(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "vdmadrl.cli", *args], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _wait_for(path: Path, proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    t0 = time.monotonic()
    while not (path.exists() and path.stat().st_size > 0):
        if proc.poll() is not None:
            raise AssertionError(f"the owner ended first: {proc.communicate()}")
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"{path} did not appear in {timeout_s} s")
        time.sleep(0.05)


def test_a_second_reproduce_on_the_same_out_refuses_with_one_line(tmp_path):
    """The first `reproduce --preset smoke` owns OUT (its lock names its PID); the second,
    started while it runs, exits 2 with one line naming the folder and the first's PID,
    before doing anything: the first's config.json is untouched."""
    out = tmp_path / "run"
    first = _cli("reproduce", "--preset", "smoke", "--out", str(out), "--jobs", "1")
    try:
        _wait_for(out / LOCK_FILE, first)
        _wait_for(out / "config.json", first)
        before = (out / "config.json").stat().st_mtime_ns
        second = _cli("reproduce", "--preset", "smoke", "--out", str(out), "--jobs", "1")
        _, err = second.communicate(timeout=120)
        assert first.poll() is None, "the first run should still be running"
    finally:
        first.kill()
        first.communicate()
    assert second.returncode == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"error: {out} is in use by another vdmadrl command (pid "
                               f"{first.pid} on "), lines[0]
    assert "reproduce" in lines[0] and "Traceback" not in err
    assert (out / "config.json").stat().st_mtime_ns == before


HOLD = ("import sys, time\nfrom vdmadrl.io import folder_lock\n"
        "with folder_lock(sys.argv[1]):\n    print('locked', flush=True)\n"
        "    time.sleep(float(sys.argv[2]))\n")


def _holder(folder: Path, seconds: float) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(folder), str(seconds)],
                            env=_env(), stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc


def test_a_lock_left_by_a_killed_process_does_not_block(tmp_path):
    """A process holding the lock is killed with SIGKILL: its lock file stays, recording
    its PID, and the next owner takes the folder at once."""
    proc = _holder(tmp_path, 600)
    with pytest.raises(FolderInUse, match=rf"in use by another vdmadrl command \(pid {proc.pid} "):
        with folder_lock(tmp_path):
            pass
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    left = tmp_path / LOCK_FILE
    assert json.loads(left.read_text())["pid"] == proc.pid  # the stale file is still there
    with folder_lock(tmp_path) as path:
        assert json.loads(path.read_text())["pid"] == os.getpid()
    assert not left.exists()


def test_the_lock_file_goes_when_its_owner_ends(tmp_path):
    """An owner that ends normally removes its lock file; the folder is free afterwards."""
    proc = _holder(tmp_path, 0.2)
    assert proc.wait(timeout=30) == 0
    assert not (tmp_path / LOCK_FILE).exists()
    with folder_lock(tmp_path):
        assert (tmp_path / LOCK_FILE).exists()
