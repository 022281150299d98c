"""A pipeline stage is told its key and can resume its own interrupted work; parallel stages
start costliest first.

* ``StageRunner`` passes ``attempt=<stage key>`` to a stage function that takes it (``""``
  under ``force``), as an option: the key does not change.
* ``run_parallel`` starts the stages in decreasing ``cost`` (ties in the given order), and
  its progress is the cost-weighted fraction of their work done, reported from worker
  processes too.
* A training stage killed mid-way (its run folders hold checkpoints and the attempt file of
  the same key) resumes from the checkpoints and ends with the metrics of an uninterrupted
  run; under another key it starts afresh, and so does a run whose checkpoint cannot be
  resumed (its saved config differs).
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


def halves(name: str, steps: int, progress=None) -> dict:
    """A stage that reports ``progress(k, steps)`` for k = 1 .. steps."""
    for k in range(1, steps + 1):
        if progress is not None:
            progress(k, steps)
    return {"name": name}


def test_parallel_progress_is_the_cost_weighted_fraction_done(tmp_path, monkeypatch):
    """Two stages of costs 3 and 1 report their progress in halves (every report passes:
    no throttling). With one worker the heavier runs first: after its first half the bar
    is 2 x (3 x 0.5) / 4 = 0.75 of its 2 stages, after it 1.5, after the light one's half
    1.75 and at the end exactly 2. A stage of no cost among costed ones weighs their mean.
    A stage's first report is taken as work found done (a resumed stage's), 0.75 and then
    0.25 more: the bar's initial value, out of its rate; a stage that reports nothing is
    done here when it finishes."""
    import vdmadrl.stages as stages

    monkeypatch.setattr(stages, "REPORT_EVERY_S", 0.0)
    seen: list[tuple[str, float, int, float]] = []
    runner = StageRunner(tmp_path / "out", progress=lambda *a: seen.append(a))
    runner.run_parallel([Stage("light", halves, {"name": "light", "steps": 2}, [], cost=1.0),
                         Stage("heavy", halves, {"name": "heavy", "steps": 2}, [], cost=3.0)],
                        label="train")
    assert [round(d, 9) for _, d, _, _ in seen] == [0.75, 1.5, 1.5, 1.75, 2.0, 2.0, 2.0]
    assert {(label, total) for label, _, total, _ in seen} == {("train", 2)}
    # each stage's first report counts as found done (here: the first halves)
    assert [round(r, 9) for *_, r in seen] == [0.75] * 3 + [1.0] * 4
    seen.clear()
    StageRunner(tmp_path / "out2", progress=lambda *a: seen.append(a)).run_parallel(
        [Stage("costed", halves, {"name": "a", "steps": 1}, [], cost=2.0),
         Stage("free", halves, {"name": "b", "steps": 1}, [])])
    assert [round(d, 9) for _, d, _, _ in seen] == [1.0, 1.0, 2.0, 2.0, 2.0]
    seen.clear()  # stages that report nothing: their work counts as done here, not resumed
    StageRunner(tmp_path / "out3", progress=lambda *a: seen.append(a)).run_parallel(
        [Stage(n, record, {"log": str(tmp_path / "log.jsonl"), "name": n}, []) for n in "ab"])
    assert [(d, r) for _, d, _, r in seen] == [(1.0, 0.0), (2.0, 0.0), (2, 0.0)]


def test_worker_processes_report_their_progress(tmp_path):
    """Through the process pool, each stage's last report (done = total) reaches this
    process, throttled reports come in order, and the bar ends at the number of stages."""
    seen: list[tuple[str, float, int, float]] = []
    runner = StageRunner(tmp_path / "out", n_workers=2, progress=lambda *a: seen.append(a))
    facts = runner.run_parallel([Stage(n, halves, {"name": n, "steps": 3}, [], cost=1.0)
                                 for n in ("a", "b", "c")])
    assert {f["name"] for f in facts.values()} == {"a", "b", "c"}
    done = [d for _, d, _, _ in seen]
    assert done == sorted(done) and done[-1] == 3 and len(done) >= 3
    assert all(0 < d <= 3 for d in done)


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


def record_slowly(log: str, name: str, seconds: float, fail: bool = False) -> dict:
    """:func:`record` after ``seconds``; raises instead when ``fail``."""
    import time

    time.sleep(seconds)
    if fail:
        raise RuntimeError(f"stage {name} failed")
    return record(log, name)


def test_a_failing_stage_cancels_the_queue_and_keeps_the_running_work(tmp_path):
    """Two worker processes, stages a (fails at once), b (2 s), then eight of 0.3 s: a's
    error is raised; b, running when a failed, finishes and is stamped (its work is not lost
    to the next run). The executor hands out up to n_workers + 1 calls ahead, so a few of the
    short stages start before the failure is seen (and are stamped too); the rest never run.
    """
    log = tmp_path / "log.jsonl"
    runner = StageRunner(tmp_path / "out", n_workers=2)
    short = [f"s{i}" for i in range(8)]
    stages = [Stage(n, record_slowly, {"log": str(log), "name": n, "seconds": t,
                                       "fail": n == "a"}, [])
              for n, t in [("a", 0.0), ("b", 2.0), *((n, 0.3) for n in short)]]
    with pytest.raises(RuntimeError, match="stage a failed"):
        runner.run_parallel(stages)
    ran = [x["name"] for x in _lines(log)]
    assert "b" in ran and len(set(short) & set(ran)) < len(short)
    stamps = {p.stem for p in (tmp_path / "out" / ".stamps").glob("*.json")}
    assert stamps == set(ran)


def _rows(path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


class _Killed(Exception):
    pass


def _offline_config():
    from vdmadrl.marl.config import LearnerConfig, OfflineConfig, TrainConfig

    return TrainConfig(tensorboard=False, checkpoint_every=10,
                       learner=LearnerConfig(agent_hidden=(8,), target_update_interval=5),
                       offline=OfflineConfig(n_updates=40, batch_size=8))


def _kill_after(n: int):
    def kill(done: int, total: int, info: dict) -> None:
        if done >= n:
            raise _Killed
    return kill


@pytest.fixture()
def resumed_log(caplog):
    """The update numbers the training loops said they resumed at."""
    import re

    caplog.set_level("INFO", logger="vdmadrl")

    def updates() -> list[int]:
        return [int(m.group(1)) for r in caplog.records
                if (m := re.search(r"resuming .* at update (\d+)", r.getMessage()))]
    return updates


def test_an_interrupted_stacked_stage_resumes_from_its_checkpoints(tmp_path, data_and_sim,
                                                                     resumed_log):
    """Two stacked offline runs of 40 updates with a checkpoint every 10, killed after 25
    stacked updates (the progress count is over both runs), resume at update 20 under the
    same key (both runs say so): their metrics.csv equals the uninterrupted stage's, row for
    row (resume is exact), and the facts say it resumed. The same interrupted folders under
    another key are removed and trained afresh (no resumption, no ``resumed_after_s``)."""
    from vdmadrl.commands import train_runs_stacked
    from vdmadrl.pipeline import ATTEMPT_FILE, _start_or_resume, stacked_train_stage

    data, sim_dir, _ = data_and_sim
    kwargs = {"mixer": "vdn", "mode": "offline", "seeds": [3, 8], "replicates": [0, 1],
              "config": _offline_config(), "batch_cases": 2}
    whole = [tmp_path / "whole" / f"s{i}" for i in range(2)]
    stacked_train_stage(data, sim_dir, whole, **kwargs)

    def interrupted(name: str, key: str) -> list:
        outs = [tmp_path / name / f"s{i}" for i in range(2)]
        assert _start_or_resume(outs, key) is None
        with pytest.raises(_Killed):
            train_runs_stacked(data, sim_dir, outs, resume=True, progress=_kill_after(49),
                               **kwargs)
        assert all((o / ATTEMPT_FILE).exists() and (o / "checkpoint.pt").exists() for o in outs)
        assert not any((o / "model.pt").exists() for o in outs)
        return outs

    outs = interrupted("cut", "key1")
    facts = stacked_train_stage(data, sim_dir, outs, attempt="key1", **kwargs)
    assert resumed_log() == [20, 20]
    assert "resumed_after_s" in facts and facts["n_updates"] == 40
    for a, b in zip(whole, outs, strict=True):
        assert _rows(a / "metrics.csv") == _rows(b / "metrics.csv")

    other = interrupted("other", "key1")
    facts = stacked_train_stage(data, sim_dir, other, attempt="key2", **kwargs)
    assert resumed_log() == [20, 20] and "resumed_after_s" not in facts
    assert _rows(whole[0] / "metrics.csv") == _rows(other[0] / "metrics.csv")


def test_an_interrupted_run_resumes_and_an_unresumable_one_trains_afresh(tmp_path, data_and_sim,
                                                                        resumed_log):
    """One run (`train_stage`'s path) killed after 25 of 40 updates resumes at update 20 and
    ends as the uninterrupted run. A folder of the same key whose saved config.json differs
    from the config (as one written by code with other config fields would) cannot be
    resumed: it is trained afresh instead of failing, to the same metrics; so is one whose
    checkpoint was cut short."""
    from vdmadrl.commands import train_run
    from vdmadrl.pipeline import _start_or_resume, train_stage

    data, sim_dir, _ = data_and_sim
    kwargs = {"mixer": "vdn", "mode": "offline", "seed": 3, "replicate": 0,
              "config": _offline_config(), "batch_cases": 2}
    train_stage(data, sim_dir, tmp_path / "whole", **kwargs)

    def interrupted(name: str):
        out = tmp_path / name
        assert _start_or_resume([out], "k") is None
        with pytest.raises(_Killed):
            train_run(data, sim_dir, out, resume=True, progress=_kill_after(25), **kwargs)
        return out

    out = interrupted("cut")
    facts = train_stage(data, sim_dir, out, attempt="k", **kwargs)
    assert resumed_log() == [20] and "resumed_after_s" in facts
    assert _rows(tmp_path / "whole" / "metrics.csv") == _rows(out / "metrics.csv")

    out = interrupted("changed")
    saved = json.loads((out / "config.json").read_text())
    saved["checkpoint_every"] = 11
    (out / "config.json").write_text(json.dumps(saved))
    facts = train_stage(data, sim_dir, out, attempt="k", **kwargs)
    assert resumed_log() == [20] and "resumed_after_s" not in facts
    assert _rows(tmp_path / "whole" / "metrics.csv") == _rows(out / "metrics.csv")

    out = interrupted("cut_checkpoint")  # a checkpoint cut short, as by a full disk
    blob = (out / "checkpoint.pt").read_bytes()
    (out / "checkpoint.pt").write_bytes(blob[:len(blob) // 2])
    facts = train_stage(data, sim_dir, out, attempt="k", **kwargs)
    assert resumed_log() == [20] and "resumed_after_s" not in facts
    assert _rows(tmp_path / "whole" / "metrics.csv") == _rows(out / "metrics.csv")


def test_training_costs_rank_the_central_q_mixers_first():
    """The cost hint of a training stage is updates x trained parameters x runs: OW-QMIX (a
    256-wide central Q*) above VDN (the agents alone), online (10 epochs x 100 cases x 16
    updates = 16,000) above offline (the default 20,000 updates, at a tenth: 2,000 here), 5
    runs 5x one; and a config the default 5 levels cannot build (7 levels per agent) still
    gets a cost instead of stopping the run."""
    import dataclasses

    from vdmadrl.marl.config import LearnerConfig, OfflineConfig, OnlineConfig, TrainConfig
    from vdmadrl.pipeline import _train_cost

    train = TrainConfig(online=OnlineConfig(n_epochs=10), offline=OfflineConfig(n_updates=2000))
    cost = {(m, mode): _train_cost(train, m, mode, 1, 100) for m in ("vdn", "ow_qmix")
            for mode in ("online", "offline")}
    assert cost["ow_qmix", "online"] > cost["vdn", "online"] > cost["vdn", "offline"]
    assert cost["ow_qmix", "online"] / cost["ow_qmix", "offline"] == 16_000 / 2000
    assert _train_cost(train, "vdn", "online", 5, 100) == 5 * cost["vdn", "online"]
    seven = dataclasses.replace(train, learner=LearnerConfig(n_actions_per_agent=(7, 7)))
    assert _train_cost(seven, "vdn", "offline", 1, 100) > 0


def test_the_runner_resumes_a_training_stage_it_started(tmp_path, data_and_sim, monkeypatch,
                                                       resumed_log):
    """The wiring: a stacked training stage run by a ``StageRunner`` and killed after 25
    stacked updates is resumed at update 20 by the next runner on the same root (the key it
    passes is the one the first attempt marked), not stamped before it ends, and stamped
    after; a forced runner trains it afresh."""
    import vdmadrl.commands as commands
    from vdmadrl.pipeline import stacked_train_stage

    data, sim_dir, _ = data_and_sim
    outs = [tmp_path / "runs" / f"s{i}" for i in range(2)]
    stage = Stage("train-vdn-offline", stacked_train_stage,
                  {"data": data, "sim_dir": sim_dir, "outs": outs, "mixer": "vdn",
                   "mode": "offline", "seeds": [3, 8], "replicates": [0, 1],
                   "config": _offline_config(), "batch_cases": 2},
                  [o / "model.pt" for o in outs])
    real = commands.train_runs_stacked
    monkeypatch.setattr(commands, "train_runs_stacked",
                        lambda *a, **k: real(*a, **{**k, "progress": _kill_after(49)}))
    with pytest.raises(_Killed):
        StageRunner(tmp_path / "root").run(stage)
    assert not (tmp_path / "root" / ".stamps" / "train-vdn-offline.json").exists()
    monkeypatch.setattr(commands, "train_runs_stacked", real)
    StageRunner(tmp_path / "root").run(stage)
    assert resumed_log() == [20, 20]
    assert (tmp_path / "root" / ".stamps" / "train-vdn-offline.json").exists()
    StageRunner(tmp_path / "root", force=True).run(stage)
    assert resumed_log() == [20, 20]
