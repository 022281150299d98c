"""Stage stamps that a damaged file, an edited output or a moved folder cannot fool
(issue 25, items 3 and 4).

* A stamp that cannot be read (not UTF-8, not JSON, a JSON list, a dict without a key) is a
  stage that is not current: the stage reruns, with a warning naming the stamp; no error.
* The stamp records a digest of every output; an output edited, truncated or replaced since
  the stage ran makes the stage rerun; an unchanged output keeps it current.
* Paths inside the output folder enter the key relative to it: a finished run folder moved
  (or copied) elsewhere is current there, every stage skipped.
* A stamp of the earlier form (absolute paths in the key, no digests) is adopted once.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import pytest

from vdmadrl.stages import Stage, StageRunner, digest, relative_to_root, stable_hash


def write_rows(out: Path, n: int, log: str) -> dict:
    """A stage: ``n`` rows to ``out`` (a CSV), and a line to ``log`` to count its runs."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("x\n" + "".join(f"{i}\n" for i in range(n)))
    with open(log, "a") as fh:
        fh.write(f"{out.name}\n")
    return {"rows": n}


def total(data: Path, out: Path, log: str) -> dict:
    """A stage downstream of :func:`write_rows`: the sum of its rows."""
    rows = [int(x) for x in data.read_text().splitlines()[1:]]
    out.write_text(f"{sum(rows)}\n")
    with open(log, "a") as fh:
        fh.write(f"{out.name}\n")
    return {"sum": sum(rows)}


def pipeline(root: Path, log: Path, force: bool = False) -> StageRunner:
    """Two stages inside ``root`` (their paths absolute, as `reproduce` builds them); the log
    of runs is outside it."""
    root = root.resolve()
    runner = StageRunner(root, force=force)
    runner.run(Stage("rows", write_rows, {"out": root / "rows.csv", "n": 5, "log": str(log)},
                     [root / "rows.csv"]))
    runner.run(Stage("total", total, {"data": root / "rows.csv", "out": root / "sum.txt",
                                      "log": str(log)}, [root / "sum.txt"], after=["rows"]))
    return runner


def runs(log: Path) -> list[str]:
    return log.read_text().split() if log.exists() else []


@pytest.mark.parametrize("content", [b"\xff\xfe\x00garbage", b'{"key": "abc', b"[1, 2]",
                                     b'{"seconds": 3}', b"", b'{"key": 3}'])
def test_a_damaged_stamp_is_a_stage_that_is_not_current(tmp_path, content, caplog):
    """Each damaged stamp (not UTF-8, cut JSON, a JSON list, no key, empty, a key of another
    type) makes its stage rerun, with a warning naming the stamp, and the rerun writes a
    good stamp that the next run skips by."""
    log = tmp_path / "log.txt"
    pipeline(tmp_path / "run", log)
    stamp = tmp_path / "run" / ".stamps" / "rows.json"
    stamp.write_bytes(content)
    with caplog.at_level(logging.WARNING, logger="vdmadrl.stages"):
        runner = pipeline(tmp_path / "run", log)
    assert runs(log) == ["rows.csv", "sum.txt", "rows.csv"]  # rerun; its output is the same,
    assert runner.skipped == ["total"]                       # so the next stage is current
    assert str(stamp) in caplog.text
    assert json.loads(stamp.read_text())["key"]
    assert pipeline(tmp_path / "run", log).skipped == ["rows", "total"]


def test_an_edited_or_truncated_output_reruns_its_stage(tmp_path, caplog):
    """An unchanged output: both stages skipped. An output edited (same size) or cut in half
    after its stage ran: that stage reruns, with a warning naming the output, and so does
    the stage downstream only when its input changed (here the rerun restores the same rows,
    so the downstream is current again); an edited downstream output reruns only it."""
    log = tmp_path / "log.txt"
    root = tmp_path / "run"
    pipeline(root, log)
    assert pipeline(root, log).skipped == ["rows", "total"] and len(runs(log)) == 2

    text = (root / "rows.csv").read_text()
    (root / "rows.csv").write_text(text.replace("3", "9"))  # same length, another value
    with caplog.at_level(logging.WARNING, logger="vdmadrl.stages"):
        runner = pipeline(root, log)
    assert runner.skipped == ["total"] and runs(log)[2:] == ["rows.csv"]
    assert "rows.csv" in caplog.text and "changed" in caplog.text

    (root / "rows.csv").write_text(text[: len(text) // 2])  # truncated
    assert pipeline(root, log).skipped == ["total"] and runs(log)[3:] == ["rows.csv"]

    (root / "sum.txt").write_text("999\n")
    assert pipeline(root, log).skipped == ["rows"] and runs(log)[4:] == ["sum.txt"]
    assert (root / "sum.txt").read_text() == "10\n"


def test_a_moved_or_copied_run_folder_stays_current(tmp_path):
    """The stages' paths are absolute and inside the folder; moved to another parent, and
    copied beside itself, the folder's stages are all skipped (nothing recomputed), while a
    changed setting still reruns."""
    log = tmp_path / "log.txt"
    pipeline(tmp_path / "a" / "run", log)
    shutil.move(tmp_path / "a" / "run", tmp_path / "b" / "elsewhere")
    assert pipeline(tmp_path / "b" / "elsewhere", log).skipped == ["rows", "total"]
    shutil.copytree(tmp_path / "b" / "elsewhere", tmp_path / "copy")
    assert pipeline(tmp_path / "copy", log).skipped == ["rows", "total"]
    assert len(runs(log)) == 2
    root = (tmp_path / "copy").resolve()
    runner = StageRunner(root)
    runner.run(Stage("rows", write_rows, {"out": root / "rows.csv", "n": 6, "log": str(log)},
                     [root / "rows.csv"]))
    assert runner.skipped == [] and len(runs(log)) == 3


def test_paths_outside_the_folder_stay_in_the_key(tmp_path):
    """Only paths inside the root become relative: an input elsewhere is part of the key as
    it is, so a stage reading another file is another stage."""
    root = tmp_path / "run"
    inside = relative_to_root({"a": root / "x.csv", "b": [str(root / "y")], "c": "plain"}, root)
    assert inside == {"a": "$ROOT/x.csv", "b": ["$ROOT/y"], "c": "plain"}
    assert relative_to_root(tmp_path / "other.csv", root) == tmp_path / "other.csv"
    assert relative_to_root(Path(str(root) + "2") / "z", root) == Path(str(root) + "2") / "z"
    assert stable_hash(relative_to_root({"p": root / "x"}, root)) == \
        stable_hash(relative_to_root({"p": tmp_path / "moved" / "x"}, tmp_path / "moved"))


def test_a_folder_output_is_digested_by_its_files(tmp_path):
    """A folder's digest changes with a file's content or name, not with hidden files
    (temporary files, marks); a missing output has none."""
    d = tmp_path / "sim"
    (d / "sub").mkdir(parents=True)
    (d / "sub" / "forest.npz").write_bytes(b"abc")
    first = digest(d)
    (d / ".tmp-123").write_bytes(b"junk")
    assert digest(d) == first
    (d / "sub" / "forest.npz").write_bytes(b"abd")
    assert digest(d) != first
    assert digest(tmp_path / "missing") is None


def test_a_stamp_of_the_earlier_form_is_adopted_once(tmp_path):
    """A stamp keyed by the stage's absolute paths and without digests (what earlier versions
    wrote) counts as current once, and is rewritten with the new key and the digests."""
    log = tmp_path / "log.txt"
    root = (tmp_path / "run").resolve()
    runner = pipeline(root, log)
    stage = Stage("rows", write_rows, {"out": root / "rows.csv", "n": 5, "log": str(log)},
                  [root / "rows.csv"])
    old = stable_hash({"fn": f"{write_rows.__module__}.{write_rows.__qualname__}",
                       "kwargs": stage.kwargs, "after": []})
    stamp = root / ".stamps" / "rows.json"
    stamp.write_text(json.dumps({"key": old, "seconds": 1.0, "facts": {"rows": 5}}))
    runner = StageRunner(root)
    assert runner.run(stage) == {"rows": 5} and runner.skipped == ["rows"]
    saved = json.loads(stamp.read_text())
    assert saved["key"] != old and saved["outputs"] == {"$ROOT/rows.csv": digest(root / "rows.csv")}
    assert len(runs(log)) == 2
