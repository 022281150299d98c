"""The agents' extra inputs (sim/inputs.py): definitions on hand-made BIS tracks, the stack, the
frozen slots, the env wrapper, and offline observations equal to the online replay."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from vdmadrl.marl.config import AGENT_INPUTS, InputsConfig, TrainConfig
from vdmadrl.marl.online import BatchedEnv
from vdmadrl.signals import NEXT_STATE, STATE
from vdmadrl.sim.env import BatchedAnesthesiaEnv, CaseTable
from vdmadrl.sim.features import STATE_INDEX
from vdmadrl.sim.inputs import AgentInputs, InputsEnv, logged_observations
from vdmadrl.sim.spaces import ActionLevels, fit_state_encoder, transitions_from_dataset
from vdmadrl.sim.toy import toy_dataset
from vdmadrl.sim.training import training_transitions, wrap_env

BIS = STATE_INDEX["bis"]
F = {name: 15 + i for i, name in enumerate(AGENT_INPUTS)}  # column of each feature, stack 1


def _raw(bis) -> np.ndarray:
    """(B, 15) raw states with the given BIS (B,) and zeros elsewhere."""
    bis = np.atleast_1d(np.asarray(bis, dtype=np.float64))
    out = np.zeros((len(bis), len(STATE)))
    out[:, BIS] = bis
    return out


def _enc(b: int, value: float = 0.0) -> np.ndarray:
    return np.full((b, len(STATE)), value, np.float32)


def _run(inp: AgentInputs, bis_track) -> np.ndarray:
    """(T, D) observations of one case whose BIS is ``bis_track`` (T,)."""
    out = [inp.reset(_raw(bis_track[0]), _enc(1))[0]]
    for b in bis_track[1:]:
        out.append(inp.observe(_raw(b), _enc(1), np.array([True]))[0])
    return np.array(out)


def test_integral_of_a_constant_offset_grows_linearly_then_clips():
    """BIS 60 throughout: e = (60 - 50) / 50 = 0.2 and each 30-s step adds e * 0.5 min / 10 min
    = 0.01, the first record included, so after records 0..k the integral is 0.01 (k + 1):
    0.5 at k = 49, then 1.0 (the clip) from k = 99 on. BIS 40 is the mirror image."""
    inp = AgentInputs(AGENT_INPUTS)
    obs = _run(inp, np.full(150, 60.0))
    k = np.arange(150)
    expected = np.minimum(0.01 * (k + 1), 1.0)
    np.testing.assert_allclose(obs[:, F["bis_error_integral"]], expected, rtol=0, atol=1e-6)
    assert obs[49, F["bis_error_integral"]] == pytest.approx(0.5, abs=1e-6)
    np.testing.assert_allclose(obs[:, F["bis_error"]], 0.2, atol=1e-7)
    np.testing.assert_allclose(obs[:, F["bis_error_slope"]], 0.0, atol=0)
    low = _run(AgentInputs(("bis_error_integral",)), np.full(150, 40.0))
    np.testing.assert_allclose(low[:, 15], -expected, rtol=0, atol=1e-6)


def test_integral_scale_and_clip_are_arguments():
    """tau 5 min, clip 0.3: each step at e = 0.2 adds 0.2 * 0.5 / 5 = 0.02; clipped at 0.3
    from record 14 (15 * 0.02 = 0.3)."""
    inp = AgentInputs(("bis_error_integral",), integral_tau_min=5.0, integral_clip=0.3)
    obs = _run(inp, np.full(20, 60.0))[:, 15]
    np.testing.assert_allclose(obs, np.minimum(0.02 * (np.arange(20) + 1), 0.3), atol=1e-6)


def test_slope_error_and_time():
    """BIS 95, 90, 80, 80: e = 0.9, 0.8, 0.6, 0.6; slope e_t - e_(t-1) = 0, -0.1, -0.2, 0;
    time 0, 30, 60, 90 s = 0, 1/120, 2/120, 3/120 h; the integral sums 0.05 e:
    0.045, 0.085, 0.115, 0.145."""
    obs = _run(AgentInputs(AGENT_INPUTS), np.array([95.0, 90.0, 80.0, 80.0]))
    np.testing.assert_allclose(obs[:, F["bis_error"]], [0.9, 0.8, 0.6, 0.6], atol=1e-6)
    np.testing.assert_allclose(obs[:, F["bis_error_slope"]], [0.0, -0.1, -0.2, 0.0], atol=1e-6)
    np.testing.assert_allclose(obs[:, F["time"]], np.arange(4) / 120.0, atol=1e-7)
    np.testing.assert_allclose(obs[:, F["bis_error_integral"]], [0.045, 0.085, 0.115, 0.145],
                               atol=1e-6)


def test_features_follow_the_configured_order_after_the_state():
    """features ("time", "bis_error"): the encoded state (all 7.0 here), then time, then e."""
    inp = AgentInputs(("time", "bis_error"))
    o = inp.reset(_raw([70.0]), _enc(1, 7.0), elapsed_steps=12)
    np.testing.assert_array_equal(o[0, :15], 7.0)
    np.testing.assert_allclose(o[0, 15:], [12 * 30 / 3600, 0.4], atol=1e-7)


def test_stack_is_oldest_first_and_repeats_the_first_record():
    """stack 3 over BIS 90, 80, 70, 60 (e = 0.8, 0.6, 0.4, 0.2), one feature, the encoded
    state all t: blocks of 16, the current one last; before the first record the first
    repeats: [o0 o0 o0], [o0 o0 o1], [o0 o1 o2], [o1 o2 o3]."""
    inp = AgentInputs(("bis_error",), stack=3)
    assert inp.dim(15) == 48
    e = [0.8, 0.6, 0.4, 0.2]
    seq = [inp.reset(_raw(90.0), _enc(1, 0.0))]
    for t, b in enumerate((80.0, 70.0, 60.0), start=1):
        seq.append(inp.observe(_raw(b), _enc(1, float(t)), None))
    expected_blocks = [(0, 0, 0), (0, 0, 1), (0, 1, 2), (1, 2, 3)]
    for o, blocks in zip(seq, expected_blocks, strict=True):
        o = o[0].reshape(3, 16)
        assert o.dtype == np.float32
        np.testing.assert_allclose(o[:, 15], [e[k] for k in blocks], atol=1e-6)
        np.testing.assert_array_equal(o[:, 0], np.array(blocks, np.float32))  # encoded = t


def test_frozen_slots_do_not_change():
    """Two slots at BIS 60; slot 1's case has ended after the first step (active False): its
    observation stays bit for bit (integral 0.02, time 1/120 h), slot 0's moves on."""
    inp = AgentInputs(AGENT_INPUTS, stack=2)
    inp.reset(_raw([60.0, 60.0]), _enc(2))
    first = inp.observe(_raw([60.0, 60.0]), _enc(2), np.array([True, True]))
    for _ in range(5):
        o = inp.observe(_raw([60.0, 30.0]), _enc(2, 3.0), np.array([True, False]))
    np.testing.assert_array_equal(o[1], first[1])
    assert o[1, -4 + 1] == pytest.approx(0.02, abs=1e-7)     # integral, current block
    assert o[1, -1] == pytest.approx(1 / 120, abs=1e-7)      # time
    assert o[0, -1] == pytest.approx(6 / 120, abs=1e-7)
    assert o[0, -3] == pytest.approx(0.07, abs=1e-6)         # 7 steps at e = 0.2


def test_identity_shapes_and_errors():
    inp = AgentInputs()
    assert inp.is_identity and inp.dim(15) == 15
    enc = np.arange(30, dtype=np.float32).reshape(2, 15)
    np.testing.assert_array_equal(inp.reset(_raw([50.0, 60.0]), enc), enc)
    full = AgentInputs(AGENT_INPUTS, stack=2)
    assert not full.is_identity and full.dim(15) == 38
    assert full.reset(_raw([50.0, 60.0, 70.0]), _enc(3)).shape == (3, 38)
    assert AgentInputs.from_config(InputsConfig(("time",), stack=4)).dim(15) == 64
    with pytest.raises(ValueError, match="features"):
        AgentInputs(("bis",)).reset(_raw([50.0]), _enc(1))
    with pytest.raises(ValueError, match="stack"):
        AgentInputs((), stack=0).reset(_raw([50.0]), _enc(1))
    with pytest.raises(ValueError, match="integral_tau_min"):
        AgentInputs(("time",), integral_tau_min=0.0).reset(_raw([50.0]), _enc(1))
    with pytest.raises(RuntimeError, match="before reset"):
        AgentInputs(("time",)).observe(_raw([50.0]), _enc(1))
    with pytest.raises(ValueError, match="state_raw"):
        full.reset(np.zeros((2, 9)), _enc(2))
    full.reset(_raw([50.0, 60.0]), _enc(2))
    with pytest.raises(ValueError, match="batch of reset"):
        full.observe(_raw([50.0]), _enc(1))
    with pytest.raises(ValueError, match="active"):
        full.observe(_raw([50.0, 60.0]), _enc(2), np.array([True]))


# ---------------------------------------------------------------------------------------------
# offline == online replay
# ---------------------------------------------------------------------------------------------

LEVELS = ActionLevels(ml=np.array([[0.0, 0.5, 1.0, 2.0], [0.0, 0.3, 0.6, 1.2]]))


def _level_dataset() -> pd.DataFrame:
    """Toy cases whose recorded doses are action levels and whose volumes are their running
    sums (as the env adds them), so an env that replays the recorded signals under the
    recorded levels reproduces every recorded state exactly."""
    df = toy_dataset(4, (8, 14), seed=5, test_fraction=0.5).sort_values(["caseid", "step"])
    rng = np.random.default_rng(0)
    idx = rng.integers(0, LEVELS.n_levels, size=(len(df), 2))
    df["ppf_dose"], df["rftn_dose"] = LEVELS.ml[0, idx[:, 0]], LEVELS.ml[1, idx[:, 1]]
    for dose, vol in (("ppf_dose", "ppf_vol"), ("rftn_dose", "rftn_vol")):
        vols = []
        for _, g in df.groupby("caseid", sort=True):
            v = [0.0]
            for d in g[dose].to_numpy()[:-1]:
                v.append(v[-1] + d)
            vols += v
        df[vol] = vols
    return df.reset_index(drop=True)


class ReplayDynamics:
    """Dynamics that return each case's recorded signals at t+1, whatever the doses."""

    def __init__(self, df: pd.DataFrame) -> None:
        self.track = {int(c): g.sort_values("step")[list(NEXT_STATE)].to_numpy(np.float64)
                      for c, g in df.groupby("caseid")}

    def reset(self, case_ids, initial_state, t0_s, rng):
        self.case_ids, self.t = np.asarray(case_ids), np.zeros(len(case_ids), dtype=np.int64)
        return initial_state

    def step(self, state_raw, doses_ml):
        self.t += 1
        return np.stack([self.track[int(c)][min(t, len(self.track[int(c)]) - 1)]
                         for c, t in zip(self.case_ids, self.t, strict=True)])


def test_offline_observations_equal_the_wrapper_replaying_the_record():
    """The wrapper over an env replaying the record (4 cases in one batch of different
    lengths, so shorter ones freeze) under the recorded levels sees, step for step, the
    observations ``training_transitions`` builds from the same cases: state and next_state,
    bit for bit; rewards, levels and ends as without inputs."""
    df = _level_dataset()
    enc = fit_state_encoder(df, split=None)
    cfg = TrainConfig(inputs=InputsConfig(features=AGENT_INPUTS, stack=3))
    sim = SimpleNamespace(encoder=enc, levels=LEVELS)
    tr = training_transitions(sim, df, cfg)
    plain = transitions_from_dataset(df, enc, LEVELS)
    assert tr.state.shape == (len(plain), 3 * 19) and tr.state.dtype == np.float32
    for name in ("actions", "last_actions", "reward", "truncated", "caseid", "step"):
        np.testing.assert_array_equal(getattr(tr, name), getattr(plain, name))
    np.testing.assert_array_equal(tr.state[:, -19:-4], plain.state)       # current block

    cases = CaseTable.from_dataset(df)
    base = BatchedAnesthesiaEnv(ReplayDynamics(df), cases, enc, LEVELS, batch_size=len(cases))
    env = wrap_env(base, cfg)
    assert isinstance(env, InputsEnv) and isinstance(env, BatchedEnv)
    assert env.state_dim == 57 and env.n_actions == 4 and env.batch_size == 4
    obs = env.reset(cases.caseid)
    np.testing.assert_array_equal(env.last_actions, base.last_actions)
    recorded = {int(c): tr.actions[tr.caseid == c] for c in cases.caseid}
    seen: dict[int, list] = {int(c): [] for c in cases.caseid}
    for t in range(int(cases.n_steps.max())):
        a = np.stack([recorded[int(c)][min(t, len(recorded[int(c)]) - 1)] for c in cases.caseid])
        live = base.active.copy()
        nxt, reward, _, truncated, info = env.step(a)
        for i, c in enumerate(cases.caseid):
            if live[i]:
                seen[int(c)].append((obs[i], nxt[i], reward[i], truncated[i]))
        obs = nxt
    for c in cases.caseid:
        rows = tr.caseid == c
        s, s2, r, trunc = (np.array(x) for x in zip(*seen[int(c)], strict=True))
        np.testing.assert_array_equal(s, tr.state[rows])
        np.testing.assert_array_equal(s2, tr.next_state[rows])
        np.testing.assert_array_equal(r, tr.reward[rows])
        np.testing.assert_array_equal(trunc, tr.truncated[rows])


def test_a_gap_restarts_the_running_inputs_but_not_the_clock(hand_df):
    """hand_frame's case 7 has steps 0, 1, 2, 4, 5 with BIS 90, 80, 70, 60, 50: the runs are
    pairs (0, 1), (1, 2) and (4, 5). At step 4 the integral starts again (0.05 * e = 0.05 *
    0.2 = 0.01), the slope is 0, and the time is 4 steps = 2 min = 1/30 h; its next state
    (step 5, BIS 50, e = 0) keeps the integral at 0.01 and has slope -0.2."""
    df = hand_df
    enc = fit_state_encoder(df, split=None)
    obs, nxt, caseid, step = logged_observations(df, enc, AgentInputs(AGENT_INPUTS), split="train")
    assert caseid.tolist() == [7, 7, 7] and step.tolist() == [0, 1, 4]
    np.testing.assert_allclose(obs[:, F["bis_error_integral"]], [0.04, 0.07, 0.01], atol=1e-6)
    np.testing.assert_allclose(obs[:, F["bis_error_slope"]], [0.0, -0.2, 0.0], atol=1e-6)
    np.testing.assert_allclose(obs[:, F["time"]], [0.0, 1 / 120, 4 / 120], atol=1e-7)
    np.testing.assert_allclose(nxt[2, [F["bis_error"], F["bis_error_integral"],
                                       F["bis_error_slope"], F["time"]]],
                               [0.0, 0.01, -0.2, 5 / 120], atol=1e-6)


def test_default_config_is_the_paper_bit_for_bit():
    df = _level_dataset()
    enc = fit_state_encoder(df, split=None)
    sim = SimpleNamespace(encoder=enc, levels=LEVELS)
    tr = training_transitions(sim, df, TrainConfig())
    plain = transitions_from_dataset(df, enc, LEVELS)
    np.testing.assert_array_equal(tr.state, plain.state)
    np.testing.assert_array_equal(tr.next_state, plain.next_state)
    base = BatchedAnesthesiaEnv(ReplayDynamics(df), CaseTable.from_dataset(df), enc, LEVELS,
                                batch_size=2)
    assert wrap_env(base, TrainConfig()) is base


def test_online_training_runs_in_the_wrapped_env(tmp_path):
    """Two rounds of Algorithm 1 in the wrapped env: the learner takes the wrapper's width as
    its state_dim (agents and mixer) and the replay buffer holds (2 * 17)-wide observations."""
    pytest.importorskip("torch")
    from vdmadrl.marl.config import LearnerConfig, OnlineConfig
    from vdmadrl.marl.learner import Learner
    from vdmadrl.marl.train import MODEL_FILE, run_training

    df = _level_dataset()
    enc = fit_state_encoder(df, split=None)
    cfg = TrainConfig(mode="online", tensorboard=False,
                      inputs=InputsConfig(features=("bis_error", "bis_error_integral"), stack=2),
                      learner=LearnerConfig(mixer="qmix", agent_hidden=(8,)),
                      online=OnlineConfig(batch_size=8, updates_per_case=1, learning_starts=8))
    cases = CaseTable.from_dataset(df)
    env = wrap_env(BatchedAnesthesiaEnv(ReplayDynamics(df), cases, enc, LEVELS, batch_size=2),
                   cfg)
    run_training(cfg, tmp_path, env=env, case_ids=cases.caseid)
    assert Learner.load(tmp_path / MODEL_FILE).state_dim == 34
