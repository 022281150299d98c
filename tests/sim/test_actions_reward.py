"""The run's actions and reward (TrainEnvConfig): reward_sigma, action_change_penalty,
n_levels and levels_per_kg, online (the env) and offline (the transitions) alike."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from vdmadrl.marl.config import TrainConfig, TrainEnvConfig
from vdmadrl.sim.env import BatchedAnesthesiaEnv, CaseTable
from vdmadrl.sim.levels import (
    PerKgActionLevels,
    fit_per_kg_action_levels,
    fit_run_levels,
    levels_from_dict,
    load_run_levels,
    save_run_levels,
)
from vdmadrl.sim.reward import gaussian_bis_reward
from vdmadrl.sim.shaping import ActionChangePenaltyEnv, action_change_penalty
from vdmadrl.sim.spaces import ActionLevels, fit_action_levels, fit_state_encoder
from vdmadrl.sim.training import run_levels, train_reward, training_env, training_transitions

LEVELS = ActionLevels(ml=np.array([[0.0, 0.5, 1.0], [0.0, 0.1, 0.2]]), method="quantile")


class BisFromDose:
    """Next BIS = 30 + 20 x propofol mL (levels 0, 1, 2 -> BIS 30, 40, 50); the rest stays."""

    def reset(self, case_ids, initial_state, t0_s, rng):
        return initial_state

    def step(self, state_raw, doses_ml):
        from vdmadrl.sim.features import NEXT_STATE_IN_STATE

        nxt = state_raw[:, NEXT_STATE_IN_STATE].copy()
        nxt[:, 0] = 30.0 + 20.0 * doses_ml[:, 0]
        return nxt


def fake_sim(df: pd.DataFrame, levels: ActionLevels = LEVELS) -> SimpleNamespace:
    return SimpleNamespace(encoder=fit_state_encoder(df, split=None), levels=levels,
                           dynamics=BisFromDose)


def cfg(**env) -> TrainConfig:
    return TrainConfig(env=TrainEnvConfig(**env), tensorboard=False)


def two_cases(weights=(70.0, 70.0), lengths=(3, 2)) -> pd.DataFrame:
    """Two training cases of ``lengths`` steps (one more record each) and these weights."""
    rows = []
    for cid, (w, n) in enumerate(zip(weights, lengths, strict=True), start=1):
        for k in range(n + 1):
            rows.append({"caseid": cid, "step": k, "t_s": 30.0 * k, "department": "general",
                         "age": 50.0, "sex": 1.0, "weight": w, "height": 175.0, "bis": 90.0,
                         "mbp": 80.0, "hr": 70.0, "bt": 36.5, "rr": 12.0, "ppf_cp": 0.0,
                         "ppf_ce": 0.0, "rftn_cp": 0.0, "rftn_ce": 0.0, "ppf_vol": 0.0,
                         "rftn_vol": 0.0, "ppf_dose": 1.0, "rftn_dose": 0.2, "split": "train"})
    return pd.DataFrame(rows)


# --------------------------------------------------------------------------- reward_sigma
def test_sigma_20_is_the_papers_reward_exactly():
    """The default config's reward is the paper's function itself, exp(-(BIS-50)^2 / 800):
    1 at 50, exp(-1/8) = 0.8825 at 40 and 60, exp(-1/2) = 0.6065 at 30."""
    fn = train_reward(TrainConfig())
    assert fn is gaussian_bis_reward
    np.testing.assert_array_equal(fn(np.array([50.0, 40.0, 60.0, 30.0])),
                                  np.exp(-np.array([0.0, 100, 100, 400]) / 800.0))
    assert train_reward(cfg(reward_sigma=20.0)) is gaussian_bis_reward


def test_online_env_uses_reward_sigma():
    """sigma 10, propofol levels 0, 1, 2 -> BIS 30, 40, 50 -> rewards exp(-400/200) = e^-2,
    exp(-100/200) = e^-0.5 and 1 (the paper's sigma 20 would give e^-0.5, e^-0.125, 1)."""
    df = two_cases(lengths=(3, 3))
    env = training_env(fake_sim(df), df, cfg(reward_sigma=10.0), batch_size=2, seed=0)
    env.reset(np.array([1, 2]))
    got = [env.step(np.array([[k, 0], [k, 0]]))[1][0] for k in (0, 1, 2)]
    np.testing.assert_allclose(got, np.exp([-2.0, -0.5, 0.0]), rtol=1e-6)


def test_offline_transitions_use_reward_sigma(hand_df):
    """Case 7 of the hand frame (BIS 90, 80, 70, gap, 60, 50) gives pairs with next BIS 80, 70
    and 50: with sigma 10 the rewards are exp(-900/200), exp(-400/200), 1."""
    train = hand_df[hand_df["split"] == "train"]
    tr = training_transitions(fake_sim(hand_df), train, cfg(reward_sigma=10.0))
    np.testing.assert_allclose(tr.reward, np.exp([-4.5, -2.0, 0.0]), rtol=1e-6)


# --------------------------------------------------------------------------- change penalty
def test_penalty_arithmetic():
    """0.5 x (|3-1| + |0-2|) = 2 and 0.5 x 0 = 0."""
    np.testing.assert_array_equal(
        action_change_penalty(np.array([[3, 0], [1, 1]]), np.array([[1, 2], [1, 1]]), 0.5),
        [2.0, 0.0])
    with pytest.raises(ValueError, match="alike"):
        action_change_penalty(np.zeros((2, 2)), np.zeros((2, 1)), 0.5)


def test_online_penalty_from_the_envs_last_actions():
    """c = 0.05; slot 0 (3 steps) plays (1,2), (1,2), (0,0) from the start level (0,0): it
    pays 0.05 x 3, 0, 0.05 x 3 on rewards exp(-1/8) (BIS 40), exp(-1/8), exp(-1/2) (BIS 30).
    Slot 1 (2 steps) plays (2,2), (2,1): 0.05 x 4 then 0.05 x 1 on rewards 1, 1; at step 3
    its case has ended: reward 0 and no penalty, whatever it asks."""
    df = two_cases(lengths=(3, 2))
    env = training_env(fake_sim(df), df, cfg(action_change_penalty=0.05), batch_size=2, seed=0)
    assert isinstance(env, ActionChangePenaltyEnv)
    env.reset(np.array([1, 2]))
    np.testing.assert_array_equal(env.last_actions, 0)
    r = np.array([env.step(np.array(a))[1] for a in ([[1, 2], [2, 2]], [[1, 2], [2, 1]],
                                                     [[0, 0], [0, 0]])])
    e8, e2 = np.exp(-1 / 8), np.exp(-1 / 2)
    np.testing.assert_allclose(r[:, 0], [e8 - 0.15, e8, e2 - 0.15], rtol=1e-6)
    np.testing.assert_allclose(r[:, 1], [1 - 0.2, 1 - 0.05, 0.0], rtol=1e-6, atol=1e-7)
    # the paper's run is not wrapped at all
    assert isinstance(training_env(fake_sim(df), df, cfg(), batch_size=2, seed=0),
                      BatchedAnesthesiaEnv)


def test_offline_penalty_from_the_transitions_last_actions(hand_df):
    """Case 7's recorded doses (1.0, 0.2 mL) are level (2, 2) at every step; the previous
    level is (0, 0) at the start of each run (step 0 and after the gap at step 3), so with
    c = 0.1 the three pairs pay 0.4, 0, 0.4."""
    train = hand_df[hand_df["split"] == "train"]
    sim = fake_sim(hand_df)
    plain = training_transitions(sim, train, cfg())
    shaped = training_transitions(sim, train, cfg(action_change_penalty=0.1))
    np.testing.assert_array_equal(shaped.actions, 2)
    np.testing.assert_array_equal(shaped.last_actions, [[0, 0], [2, 2], [0, 0]])
    np.testing.assert_allclose(plain.reward - shaped.reward, [0.4, 0.0, 0.4], rtol=1e-6)
    assert shaped.reward.dtype == np.float32


# --------------------------------------------------------------------------- n_levels
def test_n_levels_refits_on_the_training_split_with_the_simulators_method(toy_df):
    """K = 3 quantile levels: 0 and the positive doses' quantiles at 1/4 and 3/4; K = 4
    linear: 0 and q99 x (1/3, 2/3, 1); the simulator's own K gives its levels back."""
    train = toy_df[toy_df["split"] == "train"]
    sim = fake_sim(toy_df, fit_action_levels(toy_df, 5))
    lv = run_levels(sim, train, cfg(n_levels=3))
    assert lv.n_levels == 3 and lv.method == "quantile"
    for a, col in enumerate(("ppf_dose", "rftn_dose")):
        pos = train[col].to_numpy()[train[col].to_numpy() > 1e-3]
        np.testing.assert_allclose(lv.ml[a], [0.0, *np.quantile(pos, [0.25, 0.75])])
    assert run_levels(sim, train, cfg(n_levels=5)) is sim.levels
    assert run_levels(sim, train, cfg()) is sim.levels
    lin = run_levels(fake_sim(toy_df, fit_action_levels(toy_df, 5, method="linear")), train,
                     cfg(n_levels=4))
    pos = train["ppf_dose"].to_numpy()[train["ppf_dose"].to_numpy() > 1e-3]
    np.testing.assert_allclose(lin.ml[0], np.quantile(pos, 0.99) * np.array([0, 1, 2, 3]) / 3)


def test_offline_transitions_and_env_use_the_refitted_levels(toy_df):
    train = toy_df[toy_df["split"] == "train"]
    sim = fake_sim(toy_df, fit_action_levels(toy_df, 5))
    c = cfg(n_levels=3)
    assert training_transitions(sim, train, c).actions.max() == 2
    assert training_env(sim, train, c, batch_size=2, seed=0).n_actions == 3


# --------------------------------------------------------------------------- levels_per_kg
PER_KG = PerKgActionLevels(ml=np.array([[0.0, 0.01, 0.03], [0.0, 0.002, 0.005]]))


def test_per_kg_doses_for_two_weights():
    """Level (2, 1) at 50 kg: 0.03 x 50 = 1.5 mL and 0.002 x 50 = 0.1 mL; at 80 kg: 2.4 and
    0.16 mL; capped at the pump's 10 mL (level 2 at 400 kg would be 12 mL)."""
    got = PER_KG.doses(np.array([[2, 1], [2, 1], [2, 0]]), weight_kg=np.array([50.0, 80.0, 400.0]))
    np.testing.assert_allclose(got, [[1.5, 0.1], [2.4, 0.16], [10.0, 0.0]])
    with pytest.raises(ValueError, match="weight"):
        PER_KG.doses(np.array([[1, 1]]))
    with pytest.raises(ValueError, match="weight_kg must be finite"):
        PER_KG.doses(np.array([[1, 1]]), weight_kg=np.array([0.0]))


def test_per_kg_nearest():
    """1.5 mL propofol is 0.03 mL/kg at 50 kg (level 2) but 0.01875 at 80 kg (level 1: the
    midpoint to level 2 is 0.02)."""
    got = PER_KG.nearest(np.array([[1.5, 0.1], [1.5, 0.1]]), weight_kg=np.array([50.0, 80.0]))
    np.testing.assert_array_equal(got, [[2, 1], [1, 1]])


def test_env_step_doses_each_slot_by_its_weight():
    df = two_cases(weights=(50.0, 80.0), lengths=(2, 2))
    env = BatchedAnesthesiaEnv(BisFromDose(), CaseTable.from_dataset(df), fit_state_encoder(
        df, split=None), PER_KG, batch_size=2)
    env.reset(np.array([1, 2]))
    info = env.step(np.array([[2, 1], [2, 1]]))[4]
    np.testing.assert_allclose(info["doses_ml"], [[1.5, 0.1], [2.4, 0.16]])
    np.testing.assert_array_equal(info["last_actions"], [[2, 1], [2, 1]])
    # doses in mL map back through each slot's weight: 1.5 mL is level 2 at 50 kg, 1 at 80
    info = env.step_doses(np.array([[1.5, 0.1], [1.5, 0.1]]))[4]
    np.testing.assert_array_equal(info["last_actions"], [[2, 1], [1, 1]])


def test_offline_mapping_per_kg(hand_df):
    """Case 7 weighs 70 kg: 1.0 mL propofol is 0.0143 mL/kg (level 1: between the midpoints
    0.005 and 0.02), 0.2 mL remifentanil 0.00286 mL/kg (level 1: midpoints 0.001, 0.0035)."""
    from vdmadrl.sim.spaces import transitions_from_dataset

    tr = transitions_from_dataset(hand_df, fit_state_encoder(hand_df, split=None), PER_KG,
                                  split="train")
    np.testing.assert_array_equal(tr.actions, 1)


def test_fit_per_kg_levels_on_recorded_per_kg_doses():
    """50 kg doses 1, 2, 0 mL and 100 kg doses 1, 4, 0.0005 mL: per-kg positives 0.02, 0.04,
    0.01, 0.04 (0.0005 mL is no infusion); K = 3 quantiles at 1/4 and 3/4 of
    [0.01, 0.02, 0.04, 0.04] are 0.0175 and 0.04. Remifentanil at a tenth: 0.00175, 0.004."""
    df = pd.DataFrame({"weight": [50.0, 50, 50, 100, 100, 100],
                       "ppf_dose": [1.0, 2, 0, 1, 4, 0.0005],
                       "rftn_dose": [0.1, 0.2, 0, 0.1, 0.4, 0.00005]})
    lv = fit_per_kg_action_levels(df, 3, split=None)
    assert isinstance(lv, PerKgActionLevels) and lv.per_kg
    np.testing.assert_allclose(lv.ml_per_kg, [[0.0, 0.0175, 0.04], [0.0, 0.00175, 0.004]])
    again = fit_run_levels(LEVELS, df, n_levels=3, per_kg=True)
    np.testing.assert_array_equal(again.ml, lv.ml)
    assert again.method == "quantile"


def test_levels_per_kg_in_the_training_env():
    """levels_per_kg = True: the env doses by weight; with the simulator's K (3 here)."""
    df = two_cases(weights=(50.0, 80.0), lengths=(2, 2))
    df.loc[df["caseid"] == 2, ["ppf_dose", "rftn_dose"]] = [2.0, 0.5]
    env = training_env(fake_sim(df), df, cfg(levels_per_kg=True), batch_size=2, seed=0)
    assert env.levels.per_kg and env.n_actions == 3
    env.reset(np.array([1, 2]))
    info = env.step(np.array([[1, 1], [1, 1]]))[4]
    np.testing.assert_allclose(info["doses_ml"], env.levels.ml[:, 1][None, :]
                               * np.array([[50.0], [80.0]]))


def test_run_levels_round_trip(tmp_path):
    assert load_run_levels(tmp_path) is None
    for lv in (PER_KG, LEVELS):
        save_run_levels(tmp_path, lv)
        back = load_run_levels(tmp_path)
        assert type(back) is type(lv)
        np.testing.assert_array_equal(back.ml, lv.ml)
    with pytest.raises(ValueError, match="unknown levels unit"):
        levels_from_dict({**LEVELS.to_dict(), "unit": "mg"})
    (tmp_path / "levels.json").write_text('{"ml": [[0, 1]]}')
    with pytest.raises(ValueError, match=r"levels\.json"):
        load_run_levels(tmp_path)


def test_config_rejects_bad_values():
    for field, value in (("action_change_penalty", -0.1), ("n_levels", 1), ("reward_sigma", 0.0)):
        with pytest.raises(ValueError, match=field):
            TrainEnvConfig(**{field: value})
