"""run_training: files, config round trip, and resume == uninterrupted."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from vdmadrl.marl.config import (
    LearnerConfig,
    OfflineConfig,
    OnlineConfig,
    TrainConfig,
    config_from_dict,
)
from vdmadrl.marl.games import ToyBatchedEnv
from vdmadrl.marl.learner import Learner
from vdmadrl.marl.recurrent import RecurrentLearner, load_learner, offline_dataset
from vdmadrl.marl.train import ResumeError, _CsvLog, run_training


class Interrupt(Exception):
    pass


GRU = {"agent": "gru", "rnn_hidden": 16, "sequence_length": 4, "burn_in": 1}
"""A small GRU agent (``LearnerConfig`` fields)."""


def online_config(mixer: str = "qmix", agent: str = "mlp", **kw) -> TrainConfig:
    return TrainConfig(
        mode="online", seed=3, tensorboard=False, checkpoint_every=kw.pop("checkpoint_every", 10),
        learner=LearnerConfig(mixer=mixer, agent_hidden=(16,), target_update_interval=7,
                              **(GRU if agent == "gru" else {})),
        online=OnlineConfig(n_epochs=2, batch_size=16, updates_per_case=3, learning_starts=16,
                            buffer_capacity=500))


def offline_config(mixer: str = "cw_qmix", agent: str = "mlp") -> TrainConfig:
    return TrainConfig(
        mode="offline", seed=5, tensorboard=False, checkpoint_every=10,
        learner=LearnerConfig(mixer=mixer, agent_hidden=(16,), target_update_interval=7,
                              cql_alpha=0.1,
                              mixer_kwargs={"central_embed_dim": 32} if "w_qmix" in mixer else {},
                              **(GRU if agent == "gru" else {})),
        offline=OfflineConfig(n_updates=35, batch_size=16))


def offline_data(cfg: TrainConfig, clinician_set):
    """The clinician cases as the run's agents train on them (``marl.recurrent.offline_dataset``
    with the ``caseid`` and ``step`` of each row)."""
    ts, case_ids = clinician_set
    steps = np.concatenate([np.arange(n) for n in np.unique(case_ids, return_counts=True)[1]])
    return offline_dataset({**ts.arrays(), "caseid": case_ids, "step": steps}, cfg.learner)


def read_csv(path):
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def same_params(a: Learner, b: Learner) -> bool:
    return all(torch.equal(p, q) for p, q in zip(a.params, b.params, strict=True)) and all(
        torch.equal(p, q) for p, q in zip(a.target_mixer.parameters(), b.target_mixer.parameters(),
                                          strict=True))


def test_offline_run_writes_files_and_config_round_trips(tmp_path, clinician_set):
    ts, _ = clinician_set
    cfg = offline_config()
    calls = []
    res = run_training(cfg, tmp_path, transitions=ts, n_actions=3,
                       progress=lambda done, total, info: calls.append((done, total)))
    assert res.n_updates == 35
    assert {p.name for p in tmp_path.iterdir()} >= {"config.json", "metrics.csv", "checkpoint.pt",
                                                     "model.pt"}
    rows = read_csv(tmp_path / "metrics.csv")
    assert [int(r["update"]) for r in rows] == list(range(1, 36))
    assert {"loss", "td_loss", "central_loss", "weight_mean", "cql_penalty"} <= set(rows[0])
    assert config_from_dict(TrainConfig, json.loads((tmp_path / "config.json").read_text())) == cfg
    assert calls[-1] == (35, 35)
    model = Learner.load(tmp_path / "model.pt")
    assert same_params(model, res.learner)


def test_config_from_dict_rejects_unknown_keys():
    d = json.loads(json.dumps(__import__("dataclasses").asdict(offline_config())))
    d["learner"]["learning_rate"] = 1.0
    with pytest.raises(ValueError, match=r"learner.learning_rate"):
        config_from_dict(TrainConfig, d)


@pytest.mark.parametrize("agent", ["mlp", "gru"])
def test_offline_resume_equals_uninterrupted(tmp_path, clinician_set, agent):
    cfg = offline_config(agent=agent)
    ts = offline_data(cfg, clinician_set)
    full = run_training(cfg, tmp_path / "full", transitions=ts, n_actions=3)

    def stop_at_27(done, total, info):
        if done == 27:
            raise Interrupt

    with pytest.raises(Interrupt):
        run_training(cfg, tmp_path / "cut", transitions=ts, n_actions=3, progress=stop_at_27)
    # rows 21..27 were written after the last checkpoint (update 20) and will be redone
    assert len(read_csv(tmp_path / "cut" / "metrics.csv")) == 27
    ckpt = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=True)
    assert ckpt["learner"]["n_updates"] == 20
    resumed = run_training(cfg, tmp_path / "cut", transitions=ts, n_actions=3, resume=True)
    assert resumed.n_updates == 35
    assert same_params(full.learner, resumed.learner)
    assert read_csv(tmp_path / "full" / "metrics.csv") == read_csv(tmp_path / "cut" / "metrics.csv")


@pytest.mark.parametrize(("mixer", "agent"), [("qmix", "mlp"), ("qtran", "mlp"), ("qmix", "gru")])
def test_online_resume_equals_uninterrupted(tmp_path, mixer, agent):
    cfg = online_config(mixer, agent)
    cases = np.arange(6)
    full = run_training(cfg, tmp_path / "full", env=ToyBatchedEnv(2), case_ids=cases)

    seen = []

    def stop_mid_second_epoch(done, total, info):
        seen.append(done)
        if done == 10:  # episodes done; 12 in total (2 epochs x 6 cases, 2 per round)
            raise Interrupt

    with pytest.raises(Interrupt):
        run_training(cfg, tmp_path / "cut", env=ToyBatchedEnv(2), case_ids=cases,
                     progress=stop_mid_second_epoch)
    ckpt = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=True)
    assert 0 < ckpt["learner"]["n_updates"] < full.n_updates  # a genuine mid-run checkpoint
    assert 0 < ckpt["online_state"]["episodes"] < 12
    resumed = run_training(cfg, tmp_path / "cut", env=ToyBatchedEnv(2), case_ids=cases,
                           resume=True)
    assert resumed.episodes == full.episodes == 12
    assert resumed.env_steps == full.env_steps
    # no update until 16 transitions are stored (the first round), then 3 per case
    assert resumed.n_updates == full.n_updates == 10 * 3
    assert same_params(full.learner, resumed.learner)
    for name in ("metrics.csv", "episodes.csv"):
        assert read_csv(tmp_path / "full" / name) == read_csv(tmp_path / "cut" / name)


def test_refuses_to_overwrite_and_checks_config_on_resume(tmp_path, clinician_set):
    ts, _ = clinician_set
    cfg = offline_config("vdn")
    run_training(cfg, tmp_path, transitions=ts, n_actions=3)
    with pytest.raises(ValueError, match="already holds a run") as refused:
        run_training(cfg, tmp_path, transitions=ts, n_actions=3)
    assert not isinstance(refused.value, ResumeError)  # not an unresumable run: a user error
    other = TrainConfig(**{**cfg.__dict__, "seed": 99})
    with pytest.raises(ResumeError, match=r"config\.json differs"):
        run_training(other, tmp_path, transitions=ts, n_actions=3, resume=True)
    # a config.json written before an option existed (the option at its default) resumes;
    # one with a field this code does not know does not
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved.pop("value_check_cases") == TrainConfig().value_check_cases
    (tmp_path / "config.json").write_text(json.dumps(saved))
    run_training(cfg, tmp_path, transitions=ts, n_actions=3, resume=True)
    assert "value_check_cases" in json.loads((tmp_path / "config.json").read_text())
    (tmp_path / "config.json").write_text(json.dumps({**saved, "from_the_future": 1}))
    with pytest.raises(ResumeError, match=r"config\.json differs"):
        run_training(cfg, tmp_path, transitions=ts, n_actions=3, resume=True)
    with pytest.raises(ValueError, match="needs env"):
        run_training(online_config(), tmp_path / "x")


def test_tensorboard_is_optional(tmp_path, clinician_set):
    """With tensorboard=True the run works whether or not the package is installed."""
    import importlib.util

    ts, _ = clinician_set
    cfg = TrainConfig(mode="offline", seed=0, tensorboard=True,
                      learner=LearnerConfig(mixer="vdn", agent_hidden=(8,)),
                      offline=OfflineConfig(n_updates=3, batch_size=8))
    run_training(cfg, tmp_path, transitions=ts, n_actions=3)
    has_tb = importlib.util.find_spec("tensorboard") is not None
    assert (tmp_path / "tb").exists() == has_tb
    assert len(read_csv(tmp_path / "metrics.csv")) == 3


def _cut_run(tmp_path, ts):
    """An offline run killed after update 27; its last checkpoint is at update 20."""
    def stop_at_27(done, total, info):
        if done == 27:
            raise Interrupt

    with pytest.raises(Interrupt):
        run_training(offline_config(), tmp_path, transitions=ts, n_actions=3, progress=stop_at_27)
    return tmp_path


def test_resume_after_a_torn_csv_row(tmp_path, clinician_set):
    """A kill inside the append of row 27 can leave just ``2`` of ``27,0.41,...``: update 2 by
    its first column. The old resume kept it; now a row that is not one number per column
    is dropped, and the resumed log equals an uninterrupted run's."""
    ts, _ = clinician_set
    full = run_training(offline_config(), tmp_path / "full", transitions=ts, n_actions=3)
    cut = _cut_run(tmp_path / "cut", ts)
    text = (cut / "metrics.csv").read_text()
    lines = text.splitlines(keepends=True)
    assert lines[-1].startswith("27,")
    (cut / "metrics.csv").write_text("".join(lines[:-1]) + "2")
    resumed = run_training(offline_config(), cut, transitions=ts, n_actions=3, resume=True)
    assert same_params(full.learner, resumed.learner)
    rows = read_csv(cut / "metrics.csv")
    assert rows == read_csv(tmp_path / "full" / "metrics.csv")
    assert [int(r["update"]) for r in rows] == list(range(1, 36))
    # and the row: a row of empty values, even before the checkpoint, goes too
    log = _CsvLog(cut / "metrics.csv")
    with (cut / "metrics.csv").open("a") as fh:
        fh.write("23,,,,,,\n")
    log.truncate(lambda r: True)
    assert read_csv(cut / "metrics.csv") == rows


@pytest.mark.parametrize(("damage", "cause"), [
    ("truncated", r"(RuntimeError: PytorchStreamReader failed|OSError: \[Errno 22\])"),
    ("tampered", r"UnpicklingError: Weights only load failed"),
    ("foreign", r"expected the keys"),
])
def test_damaged_checkpoint_on_resume_is_one_clear_error(tmp_path, clinician_set, damage, cause):
    ts, _ = clinician_set
    cut = _cut_run(tmp_path, ts)
    _damage_torch_file(cut / "checkpoint.pt", damage)
    with pytest.raises(ResumeError, match=rf"checkpoint\.pt is not a vdmadrl checkpoint or is "
                                          rf"damaged \({cause}"):
        run_training(offline_config(), cut, transitions=ts, n_actions=3, resume=True)


@pytest.mark.parametrize(("damage", "cause"), [
    ("truncated", r"(RuntimeError: PytorchStreamReader failed|OSError: \[Errno 22\])"),
    ("tampered", r"UnpicklingError: Weights only load failed"),
    ("foreign", r"no learner state of format 1"),
])
def test_damaged_model_is_one_clear_error(tmp_path, clinician_set, damage, cause):
    ts, _ = clinician_set
    run_training(offline_config("vdn"), tmp_path, transitions=ts, n_actions=3)
    _damage_torch_file(tmp_path / "model.pt", damage)
    with pytest.raises(ValueError, match=rf"model\.pt is not a vdmadrl model or is damaged "
                                         rf"\({cause}"):
        Learner.load(tmp_path / "model.pt")


class _RunsCode:
    def __reduce__(self):
        return (print, ("this must never run",))


def _damage_torch_file(path, damage):
    """Cut ``path`` to half its bytes, replace it by a pickle that would run code, or by a
    torch file of something else."""
    if damage == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif damage == "tampered":
        torch.save({"learner": _RunsCode()}, path)
    else:
        torch.save({"weights": torch.zeros(3)}, path)


def test_gru_run_saves_loads_and_checks_its_data(tmp_path, clinician_set):
    """An offline GRU run: config.json round trip, model.pt loads as a RecurrentLearner with
    the run's parameters (and Learner.load refuses it), and a run refuses data cut for
    another agent type or another chunk layout."""
    cfg = offline_config("qmix", agent="gru")
    res = run_training(cfg, tmp_path / "run", transitions=offline_data(cfg, clinician_set),
                       n_actions=3)
    assert isinstance(res.learner, RecurrentLearner) and res.n_updates == 35
    assert config_from_dict(TrainConfig, json.loads((tmp_path / "run" / "config.json").read_text())) == cfg
    model = load_learner(tmp_path / "run" / "model.pt")
    assert isinstance(model, RecurrentLearner) and same_params(model, res.learner)
    with pytest.raises(ValueError, match="feed-forward"):
        Learner.load(tmp_path / "run" / "model.pt")
    ts, _ = clinician_set
    with pytest.raises(ValueError, match="SequenceSet"):
        run_training(cfg, tmp_path / "a", transitions=ts, n_actions=3)
    with pytest.raises(ValueError, match="TransitionSet"):
        run_training(offline_config("qmix"), tmp_path / "b", transitions=offline_data(cfg, clinician_set),
                     n_actions=3)
    other = TrainConfig(**{**cfg.__dict__, "learner": LearnerConfig(
        **{**cfg.learner.__dict__, "burn_in": 2})})
    with pytest.raises(ValueError, match="burn-in 1"):
        run_training(other, tmp_path / "c", transitions=offline_data(cfg, clinician_set), n_actions=3)


def test_flush_denormal_flushes_while_training_only(tmp_path, clinician_set):
    """``flushed_denormals(True)`` makes 1e-39 (a float32 denormal) times 1 exactly 0, and
    IEEE arithmetic returns on leaving it. A short run with ``flush_denormal`` (no weight
    decays into the denormal range in 35 updates) logs the same losses as the run without,
    and arithmetic after it is IEEE again."""
    import dataclasses

    import torch

    from vdmadrl.marl.train import flushed_denormals

    tiny = torch.tensor([1e-39], dtype=torch.float32)
    assert float(tiny * 1.0) > 0
    with flushed_denormals(True):
        assert float(tiny * 1.0) == 0.0
    assert float(tiny * 1.0) > 0
    ts, _ = clinician_set
    cfg = offline_config("vdn")
    run_training(cfg, tmp_path / "ieee", transitions=ts, n_actions=3)
    run_training(dataclasses.replace(cfg, flush_denormal=True), tmp_path / "flushed",
                 transitions=ts, n_actions=3)
    assert float(tiny * 1.0) > 0
    assert read_csv(tmp_path / "ieee" / "metrics.csv") == read_csv(
        tmp_path / "flushed" / "metrics.csv")
