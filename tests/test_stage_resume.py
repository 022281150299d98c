"""A pipeline stage is told its key and can resume its own interrupted work; parallel stages
start costliest first.

* ``StageRunner`` passes ``attempt=<stage key>`` to a stage function that takes it (``""``
  under ``force``), as an option: the key does not change.
* ``run_parallel`` starts the stages in decreasing ``cost`` (ties in the given order).
* A training stage killed mid-way (its run folders hold checkpoints and the attempt file of
  the same key) resumes from the checkpoints and ends with the metrics of an uninterrupted
  run; under another key, or with no key, it starts afresh.
"""

from __future__ import annotations

import csv
import json

import pytest

from vdmadrl.stages import Stage, StageRunner


def record(log: str, name: str, attempt: str = "") -> dict:
    """A stage that appends ``name`` and the key it was told to ``log`` (a JSON lines file)."""
    with open(log, "a") as fh:
        fh.write(json.dumps({"name": name, "attempt": attempt}) + "\n")
    return {}


def record_plain(log: str, name: str) -> dict:
    """As :func:`record`, without an ``attempt`` parameter."""
    return record(log, name)


def _lines(path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()]


def test_parallel_stages_start_costliest_first(tmp_path):
    """Costs 1, 5, 0, 5 in the given order a, b, c, d: run one after another (one worker)
    they go b, d (5, ties in order), a (1), c (0)."""
    log = tmp_path / "log.jsonl"
    stages = [Stage(n, record, {"log": str(log), "name": n}, [], cost=c)
              for n, c in (("a", 1.0), ("b", 5.0), ("c", 0.0), ("d", 5.0))]
    StageRunner(tmp_path / "out").run_parallel(stages)
    assert [x["name"] for x in _lines(log)] == ["b", "d", "a", "c"]


def test_a_stage_is_told_its_key_unless_forced(tmp_path):
    """``run`` and ``run_parallel`` pass the stage's key as ``attempt``; the key is the one a
    function without ``attempt`` gets for the same arguments (an option, not an input);
    ``force`` passes ``""`` (rerun from scratch)."""
    log = tmp_path / "log.jsonl"
    runner = StageRunner(tmp_path / "out")
    runner.run(Stage("one", record, {"log": str(log), "name": "one"}, []))
    runner.run_parallel([Stage("two", record, {"log": str(log), "name": "two"}, [])])
    StageRunner(tmp_path / "out", force=True).run(
        Stage("one", record, {"log": str(log), "name": "one"}, []))
    runner.run(Stage("three", record_plain, {"log": str(log), "name": "three"}, []))
    lines = _lines(log)
    assert [x["attempt"] for x in lines[:2]] == [runner.keys["one"], runner.keys["two"]]
    assert lines[0]["attempt"] and lines[2]["attempt"] == "" and lines[3]["attempt"] == ""


def _rows(path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


class _Killed(Exception):
    pass


def test_an_interrupted_training_stage_resumes_from_its_checkpoints(tmp_path, data_and_sim):
    """Two stacked offline runs of 40 updates with a checkpoint every 10, killed after 25
    stacked updates (the progress count is over both runs), resume
    at update 20 under the same key: their metrics.csv equals the uninterrupted stage's, row
    for row (resume is exact), the facts say it resumed, and no attempt file is left. Under
    another key the folders are removed and trained afresh (no ``resumed_after_s``)."""
    from vdmadrl.commands import train_runs_stacked
    from vdmadrl.marl.config import LearnerConfig, OfflineConfig, TrainConfig
    from vdmadrl.pipeline import ATTEMPT_FILE, _start_or_resume, stacked_train_stage

    data, sim_dir, _ = data_and_sim
    config = TrainConfig(tensorboard=False, checkpoint_every=10,
                         learner=LearnerConfig(agent_hidden=(8,), target_update_interval=5),
                         offline=OfflineConfig(n_updates=40, batch_size=8))
    kwargs = {"mixer": "vdn", "mode": "offline", "seeds": [3, 8], "replicates": [0, 1],
              "config": config, "batch_cases": 2}
    whole = [tmp_path / "whole" / f"s{i}" for i in range(2)]
    stacked_train_stage(data, sim_dir, whole, **kwargs)

    outs = [tmp_path / "cut" / f"s{i}" for i in range(2)]
    assert _start_or_resume(outs, "key1") == {}

    def kill(done: int, total: int, info: dict) -> None:
        if done >= 49:
            raise _Killed

    with pytest.raises(_Killed):
        train_runs_stacked(data, sim_dir, outs, resume=True, progress=kill, **kwargs)
    assert all((o / ATTEMPT_FILE).exists() and (o / "checkpoint.pt").exists() for o in outs)
    assert not any((o / "model.pt").exists() for o in outs)
    facts = stacked_train_stage(data, sim_dir, outs, attempt="key1", **kwargs)
    assert "resumed_after_s" in facts and facts["n_updates"] == 40
    for a, b in zip(whole, outs, strict=True):
        assert _rows(a / "metrics.csv") == _rows(b / "metrics.csv")
        assert not (b / ATTEMPT_FILE).exists()

    (outs[0] / "stale.txt").write_text("from the finished attempt")
    facts = stacked_train_stage(data, sim_dir, outs, attempt="key2", **kwargs)
    assert "resumed_after_s" not in facts and not (outs[0] / "stale.txt").exists()
    assert _rows(whole[0] / "metrics.csv") == _rows(outs[0] / "metrics.csv")
