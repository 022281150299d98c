"""Progress that suits a log file, and a resumed bar's rate (issue 25, item 9).

* Off a terminal (output redirected to a file or a pipe) a stage prints one plain line when
  it starts, one per 10 % and one at the end: 1,000 ticks give 11 lines, no carriage return
  (before: a line per tick, megabytes of them in a long run's log).
* A resumed stage's rate and time to go count only this invocation's work: a bar that starts
  at 500 of 1,000 and does 100 more in 10 s goes at 10 per s with 40 s to go (not 60 per s),
  and on a terminal its rate is never negative (before: "-00:00").
* A real `vdmadrl train` with stderr to a file writes its progress as such lines.
"""

from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

import vdmadrl.cli as cli
from vdmadrl.cli import _Bar

SRC = str(Path(__file__).resolve().parents[1] / "src")


class _Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_off_a_terminal_a_line_per_ten_percent(monkeypatch):
    out = io.StringIO()
    bar = _Bar("train", "update", stream=out)
    for k in range(1001):
        bar.update(k, 1000)
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue()
    assert len(lines) == 11
    assert lines[0] == "train: 0% (0/1000 updates)"
    assert [ln.split(": ")[1].split("%")[0] for ln in lines] == [str(p) for p in range(0, 101, 10)]


def test_a_resumed_bar_counts_only_this_invocations_work(monkeypatch):
    clock = _Clock()
    monkeypatch.setattr(cli.time, "monotonic", clock)
    out = io.StringIO()
    bar = _Bar("vdn offline", "update", stream=out)
    bar.update(500, 1000)
    clock.t += 10.0
    bar.update(600, 1000)
    first, second = out.getvalue().splitlines()
    assert first == "vdn offline: 50% (500/1000 updates), resumed at 500"
    assert second == "vdn offline: 60% (600/1000 updates) in 00:10, 10 update/s, 00:40 to go"


def test_fractional_resumed_progress_has_no_negative_rate(monkeypatch):
    """The parallel stages report fractions of their work and what resumed stages had done
    (``resumed``); on a terminal the tqdm bar starts there: its rate is this invocation's,
    never negative, even where the fraction and the resumed part round differently."""

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    clock = _Clock()
    monkeypatch.setattr(cli.time, "monotonic", clock)
    stream = Tty()
    bar = _Bar("train", "stage", stream=stream)
    bar.update(0.74, 3, resumed=0.74)
    bar.update(0.76, 3, resumed=0.76)
    d = bar.bar.format_dict
    assert d["n"] >= d["initial"]
    text = bar.bar.format_meter(**{**d, "elapsed": 10.0})
    assert "-" not in text.split("|")[-1], text
    bar.update(1.5, 3, resumed=0.76)
    d = bar.bar.format_dict
    assert abs(d["n"] - d["initial"] - 0.7) < 1e-9  # 1.5 done, 0.8 of it resumed
    bar.close()


def test_a_real_command_logging_to_a_file_prints_lines(tmp_path, data_and_sim):
    """300 offline updates reported one by one: 11 lines (0 % .. 100 %), no carriage return."""
    data, sim, _ = data_and_sim
    err = tmp_path / "err.log"
    env = {**os.environ, "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", "")}
    with err.open("w") as fh:
        rc = subprocess.run([sys.executable, "-m", "vdmadrl.cli", "train", "--data", str(data),
                             "--sim", str(sim), "--mixer", "vdn", "--mode", "offline",
                             "--preset", "smoke", "--out", str(tmp_path / "run"), "--set",
                             "offline.n_updates=300"], env=env, stderr=fh,
                            stdout=subprocess.DEVNULL, timeout=300).returncode
    assert rc == 0, err.read_text()
    text = err.read_text()
    assert "\r" not in text
    lines = [ln for ln in text.splitlines() if ln.startswith("vdn offline: ")]
    assert lines[-1].startswith("vdn offline: 100% (300/300 updates) in "), lines
    assert 2 <= len(lines) <= 11 and len(text.splitlines()) == len(lines), text
