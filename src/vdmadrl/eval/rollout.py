"""Run policies on patients and record what happened as ONE tidy frame.

The tidy rollout frame
----------------------
One row per policy x env x case x step; every evaluation table and figure is computed from
it (:mod:`vdmadrl.eval.metrics`, :mod:`vdmadrl.eval.figures`). Columns
(:data:`FRAME_COLUMNS`, checked by :func:`validate_frame`):

==============  ========  ==================================================================
column          dtype     meaning
==============  ========  ==================================================================
policy          str       policy name: ``"human"``, ``"clinician"``, ``"pid"``, ``"replay"``,
                          ``"qmix/online/seed0"``, ...
mixer           str       mixer registry key for trained agents, else ``""``
mode            str       ``"online"``/``"offline"`` for trained agents, else ``""``
seed            int64     training seed, -1 if not applicable
env             str       ``"learned"`` (the fitted patient model, the paper's protocol),
                          ``"true"`` (the case's true-patient physiology),
                          ``"population"`` (for real data, which has no true patient: a
                          population patient on the case's covariates) or ``"recorded"``
                          (human experience: the record itself, not a rollout)
department      str       ``"general"`` / ``"thoracic"``
caseid          int64     the case
step            int64     steps since the case's first record, 0..T (T = recorded length)
t_s             float64   s from casestart at this record
bis ... rftn_ce float64   the 9 signals of :data:`vdmadrl.signals.NEXT_STATE` at this step
                          (bis 0-100, mbp mmHg, hr /min, bt degC, rr /min, ppf_cp/ppf_ce
                          ug/mL, rftn_cp/rftn_ce ng/mL)
ppf_vol         float64   cumulative mL of propofol 20 mg/mL since the first record
rftn_vol        float64   cumulative mL of remifentanil 20 ug/mL since the first record
ppf_dose        float64   mL of propofol infused over [step, step+1) (the action at this
                          step); NaN on the last row (T), which has no action
rftn_dose       float64   the same for remifentanil
reward          float64   the shared reward of that action, r(BIS at step+1) =
                          exp(-(BIS-50)^2/(2*20^2)) (:mod:`vdmadrl.sim.reward`); NaN on the
                          last row
weight          float64   body weight, kg
==============  ========  ==================================================================

So a case of recorded length T (last step - first step) has T+1 rows (T+1 states, T actions,
T rewards) for every policy and for human experience alike, and ``sum(reward)`` over a case
is the paper's cumulative reward. A recorded case with gaps keeps its recorded rows only.

Running a policy
----------------
:func:`rollout` runs a :class:`~vdmadrl.eval.policies.Policy` on a
:class:`~vdmadrl.sim.env.BatchedAnesthesiaEnv` for each case, from the case's first record for
its recorded length (as long as the case lasted), and records what the env's ``info`` reports.
The env is the training env itself (with :class:`~vdmadrl.sim.dynamics.ModelDynamics` for the
learned model, :class:`~vdmadrl.sim.dynamics.TruePatientDynamics` for the true patient), so
there is one transition: agents step it with levels, the PID, the clinician and the replay with
doses in mL (:meth:`~vdmadrl.sim.env.BatchedAnesthesiaEnv.step_doses`, clipped to [0, 10 mL],
the pump's 1200 mL/h over 30 s).

:func:`human_frame` turns the recorded test cases into the same frame (``policy="human"``,
``env="recorded"``): the paper's "human experience" baseline.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Mapping, Sequence

import numpy as np
import pandas as pd

from vdmadrl.eval.policies import Observation, Policy, PolicyMeta
from vdmadrl.signals import NEXT_STATE, PUMP_MAX_ML_PER_STEP, STATE, STEP_S
from vdmadrl.sim.env import BatchedAnesthesiaEnv
from vdmadrl.sim.features import NEXT_STATE_IN_STATE, STATE_INDEX, VOL_IN_STATE
from vdmadrl.sim.reward import RewardFn, gaussian_bis_reward

__all__ = [
    "ENVS",
    "FRAME_COLUMNS",
    "concat_frames",
    "evaluate_policies",
    "human_frame",
    "rollout",
    "validate_frame",
]

log = logging.getLogger(__name__)

LABEL_COLUMNS: tuple[str, ...] = ("policy", "mixer", "mode", "seed", "env", "department")
FRAME_COLUMNS: tuple[str, ...] = (
    *LABEL_COLUMNS, "caseid", "step", "t_s", *NEXT_STATE, "ppf_vol", "rftn_vol",
    "ppf_dose", "rftn_dose", "reward", "weight",
)
"""The tidy rollout frame's columns, in order (see the module docstring)."""
ENVS: tuple[str, ...] = ("learned", "true", "population", "recorded")
"""Allowed values of the ``env`` column."""
_STR_COLUMNS = ("policy", "mixer", "mode", "env", "department")
_INT_COLUMNS = ("seed", "caseid", "step")
_FLOAT_COLUMNS = tuple(c for c in FRAME_COLUMNS if c not in (*_STR_COLUMNS, *_INT_COLUMNS))
_WEIGHT = STATE_INDEX["weight"]
Progress = Callable[[int, int], None]
"""``progress(cases_done, cases_total)``."""


def validate_frame(frame: pd.DataFrame, *, source: str = "rollout frame") -> pd.DataFrame:
    """Check a tidy rollout frame; return it with the columns in :data:`FRAME_COLUMNS` order.

    Raises:
        ValueError: a missing column, a non-numeric numeric column, a non-integer id, an
            unknown ``env`` or ``mode``, a duplicated (policy, env, department, caseid, step)
            row, or a
            step that is negative.
    """
    missing = [c for c in FRAME_COLUMNS if c not in frame.columns]
    if missing:
        raise ValueError(f"{source}: missing columns {missing}; expected {list(FRAME_COLUMNS)}")
    bad_num = [c for c in _FLOAT_COLUMNS if not pd.api.types.is_numeric_dtype(frame[c])]
    if bad_num:
        raise ValueError(f"{source}: columns {bad_num} must be numeric")
    bad_int = [c for c in _INT_COLUMNS if not pd.api.types.is_integer_dtype(frame[c])]
    if bad_int:
        raise ValueError(f"{source}: columns {bad_int} must be integer")
    envs = set(frame["env"].unique()) - set(ENVS)
    if envs:
        raise ValueError(f"{source}: env must be one of {ENVS}, found {sorted(envs)}")
    modes = set(frame["mode"].unique()) - {"", "online", "offline"}
    if modes:
        raise ValueError(f"{source}: mode must be '', 'online' or 'offline', found {sorted(modes)}")
    if len(frame) and int(frame["step"].min()) < 0:
        raise ValueError(f"{source}: negative steps")
    # case ids are unique within a department (a synthetic cohort numbers its cases from 1 in
    # every department), so a row is (policy, env, department, case, step)
    dup = frame.duplicated(["policy", "env", "department", "caseid", "step"])
    if dup.any():
        r = frame.loc[dup].iloc[0]
        raise ValueError(f"{source}: duplicate rows for policy {r['policy']!r}, env "
                         f"{r['env']!r}, department {r['department']!r}, case {r['caseid']}, "
                         f"step {r['step']}")
    return frame.loc[:, list(FRAME_COLUMNS)]


def concat_frames(frames: Iterable[pd.DataFrame]) -> pd.DataFrame:
    """Concatenate tidy frames (e.g. human + every policy on both envs) and validate."""
    frames = [f for f in frames if len(f)]
    if not frames:
        raise ValueError("no frames to concatenate")
    return validate_frame(pd.concat(frames, ignore_index=True))


# ---------------------------------------------------------------------------------------------
# human experience
# ---------------------------------------------------------------------------------------------


def human_frame(dataset: pd.DataFrame, case_ids: Sequence[int] | None = None, *,
                reward_fn: RewardFn = gaussian_bis_reward, split: str | None = "test"
                ) -> pd.DataFrame:
    """The recorded cases as a tidy frame: the paper's "human experience" baseline.

    Nothing is simulated: the rows are the recorded states and doses. Each case's steps are
    counted from its first record; the reward of step k is ``reward_fn(recorded BIS at step
    k+1)`` (as :func:`vdmadrl.sim.spaces.transitions_from_dataset` defines it); the last
    record has no action (NaN dose and reward); a record followed by a gap has NaN reward.
    Cumulative volumes are counted from the first record.

    Args:
        dataset: rows in the :mod:`vdmadrl.data.dataset` schema.
        case_ids: the cases to keep (default: all of ``split``).
        reward_fn: the reward of the env.
        split: keep this split (``None``: all rows); ignored when ``case_ids`` is given.
    """
    df = dataset
    if case_ids is not None:
        ids = np.asarray(case_ids, dtype=np.int64)
        df = df[df["caseid"].isin(ids)]
        absent = sorted(set(ids.tolist()) - set(df["caseid"].unique().tolist()))
        if absent:
            raise ValueError(f"cases {absent[:5]} are not in the dataset")
    elif split is not None:
        df = df[df["split"] == split]
    if df.empty:
        raise ValueError("no recorded rows to build the human-experience frame from")
    df = df.sort_values(["caseid", "step"], kind="stable").reset_index(drop=True)
    g = df.groupby("caseid", sort=False)
    step = (df["step"] - g["step"].transform("min")).to_numpy(np.int64)
    nxt_bis = g["bis"].shift(-1).to_numpy(np.float64)
    consecutive = (g["step"].shift(-1) - df["step"]).to_numpy() == 1
    last = g.cumcount(ascending=False).to_numpy() == 0
    reward = np.where(consecutive, np.asarray(reward_fn(nxt_bis), dtype=np.float64), np.nan)
    out = pd.DataFrame({
        "policy": "human", "mixer": "", "mode": "", "seed": np.int64(-1), "env": "recorded",
        "department": df["department"].astype(str).to_numpy(),
        "caseid": df["caseid"].to_numpy(np.int64), "step": step,
        "t_s": df["t_s"].to_numpy(np.float64),
    })
    for c in NEXT_STATE:
        out[c] = df[c].to_numpy(np.float64)
    for c in ("ppf_vol", "rftn_vol"):
        out[c] = (df[c] - g[c].transform("first")).to_numpy(np.float64)
    for c in ("ppf_dose", "rftn_dose"):
        out[c] = np.where(last, np.nan, df[c].to_numpy(np.float64))
    out["reward"] = reward
    out["weight"] = df["weight"].to_numpy(np.float64)
    out["seed"] = out["seed"].astype(np.int64)
    return validate_frame(out, source="human frame")


# ---------------------------------------------------------------------------------------------
# rollouts
# ---------------------------------------------------------------------------------------------


def _check_levels(out: np.ndarray, b: int) -> np.ndarray:
    out = np.asarray(out)
    if out.shape != (b, 2):
        raise ValueError(f"policy returned shape {out.shape}, expected ({b}, 2)")
    if not np.issubdtype(out.dtype, np.integer):
        raise ValueError(f"a 'levels' policy must return integer indices, got {out.dtype}")
    return out.astype(np.int64)


def _observe(env: BatchedAnesthesiaEnv, state: np.ndarray, t: int, t0: np.ndarray) -> Observation:
    """What every policy sees before step ``t`` (one clock for the batch: ``t`` and ``t_s``
    keep running for slots whose case has ended; their actions are ignored)."""
    b = env.batch_size
    return Observation(state=state, state_raw=env.state_raw.copy(),
                       step=np.full(b, t, dtype=np.int64), t_s=t0 + STEP_S * t,
                       caseid=env.caseid.copy(), last_actions=env.last_actions.copy(),
                       last_doses_ml=env.last_doses_ml.copy(), active=env.active.copy())


def _rollout_batch(policy: Policy, env: BatchedAnesthesiaEnv, env_name: str,
                   case_ids: np.ndarray, seed: Sequence[int], max_dose_ml: float) -> pd.DataFrame:
    """One batch of cases through the env's own transition; the frame of their rows."""
    if policy.output not in ("levels", "ml"):
        raise ValueError(f"policy.output must be 'levels' or 'ml', got {policy.output!r}")
    env = env.with_batch_size(len(case_ids))
    b = len(case_ids)
    state = env.reset(case_ids, seed=seed)
    horizon = env.horizon.copy()
    n_t = int(horizon.max())
    t0 = env.cases.t0_s[env.cases.index_of(case_ids)].astype(np.float64)
    states = np.empty((n_t + 1, b, len(STATE)))
    doses_rec = np.full((n_t + 1, b, 2), np.nan)
    reward_rec = np.full((n_t + 1, b), np.nan)
    states[0] = env.state_raw
    policy.reset(_observe(env, state, 0, t0))
    for t in range(n_t):
        out = policy.act(_observe(env, state, t, t0))
        if policy.output == "levels":
            state, _, _, _, info = env.step(_check_levels(out, b))
        else:
            try:
                state, _, _, _, info = env.step_doses(out, max_dose_ml=max_dose_ml)
            except ValueError as exc:
                raise ValueError(f"policy {policy.meta.name!r}: {exc}") from None
        active = info["active"]
        doses_rec[t] = np.where(active[:, None], info["doses_ml"], np.nan)
        reward_rec[t] = np.where(active, info["reward"], np.nan)
        states[t + 1] = info["state_raw"]
    return _batch_frame(policy.meta, env_name, env.cases.department[env.cases.index_of(case_ids)],
                        case_ids, t0, horizon, states, doses_rec, reward_rec)


def _batch_frame(meta: PolicyMeta, env_name: str, department: np.ndarray, case_ids: np.ndarray,
                 t0: np.ndarray, horizon: np.ndarray, states: np.ndarray, doses_rec: np.ndarray,
                 reward_rec: np.ndarray) -> pd.DataFrame:
    """(T+1, B, .) records -> the tidy rows of case b at steps 0..horizon[b], case-major."""
    b, n_t = len(case_ids), states.shape[0] - 1
    steps = np.arange(n_t + 1)
    keep = (steps[:, None] <= horizon[None, :]).T            # (B, T+1)
    sel = lambda a: np.swapaxes(a, 0, 1)[keep]               # noqa: E731
    st = sel(states)
    dz = sel(doses_rec)
    vol0 = np.swapaxes(states, 0, 1)[:, :1, VOL_IN_STATE]     # (B, 1, 2) volumes at step 0
    vol = (np.swapaxes(states, 0, 1)[:, :, VOL_IN_STATE] - vol0)[keep]
    frame = pd.DataFrame({
        "policy": meta.name, "mixer": meta.mixer, "mode": meta.mode, "seed": np.int64(meta.seed),
        "env": env_name,
        "department": np.repeat(department.astype(str), horizon + 1),
        "caseid": np.repeat(case_ids, horizon + 1),
        "step": np.broadcast_to(steps, (b, n_t + 1))[keep].astype(np.int64),
        "t_s": (t0[:, None] + STEP_S * steps[None, :])[keep],
    })
    for j, c in zip(NEXT_STATE_IN_STATE, NEXT_STATE, strict=True):
        frame[c] = st[:, j]
    frame["ppf_vol"], frame["rftn_vol"] = vol[:, 0], vol[:, 1]
    frame["ppf_dose"], frame["rftn_dose"] = dz[:, 0], dz[:, 1]
    frame["reward"] = sel(reward_rec)
    frame["weight"] = st[:, _WEIGHT]
    frame["seed"] = frame["seed"].astype(np.int64)
    return frame


def rollout(policy: Policy, env: BatchedAnesthesiaEnv, case_ids: Sequence[int] | None = None, *,
            env_name: str = "learned", batch_size: int = 256, env_seed: int = 0,
            max_dose_ml: float = PUMP_MAX_ML_PER_STEP,
            progress: Progress | None = None) -> pd.DataFrame:
    """Run ``policy`` on ``env`` for each case from its first record for its recorded length.

    Cases run ``batch_size`` at a time through the env's own transition
    (:meth:`~vdmadrl.sim.env.BatchedAnesthesiaEnv.step` for level policies,
    :meth:`~vdmadrl.sim.env.BatchedAnesthesiaEnv.step_doses` for mL policies). Each batch's
    env is reset with the seed ``[env_seed, batch index]`` (the learned model ignores it; a
    true patient with noise uses it), so the same arguments give the same frame.

    Args:
        policy: a :class:`~vdmadrl.eval.policies.Policy` (levels or mL).
        env: where to run it (its batch size is ignored: each batch gets its own slots).
        env_name: the frame's ``env`` column (:data:`ENVS`: ``"learned"``, ``"true"`` or
            ``"population"``).
        case_ids: the cases (default: every case of ``env.cases``), e.g. the test split.
        batch_size: cases stepped together.
        env_seed: seeds the dynamics' resets.
        max_dose_ml: mL doses are clipped to ``[0, max_dose_ml]`` (the pump's maximum).
        progress: optional ``progress(cases_done, cases_total)``.

    Returns:
        The tidy frame (:data:`FRAME_COLUMNS`) of this policy on this env.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if env_name not in ENVS or env_name == "recorded":
        raise ValueError(f"env_name must be one of {ENVS[:-1]}, got {env_name!r}")
    ids = env.cases.caseid if case_ids is None else np.asarray(case_ids, dtype=np.int64).ravel()
    if ids.size == 0:
        raise ValueError("no cases to roll out")
    if len(np.unique(ids)) != len(ids):
        raise ValueError("case_ids has duplicates")
    frames = []
    for k, lo in enumerate(range(0, len(ids), batch_size)):
        chunk = ids[lo:lo + batch_size]
        frames.append(_rollout_batch(policy, env, env_name, chunk, [int(env_seed), k], max_dose_ml))
        if progress is not None:
            progress(min(lo + batch_size, len(ids)), len(ids))
    log.info("rolled out %s on %s: %d cases", policy.meta.name, env_name, len(ids))
    return validate_frame(pd.concat(frames, ignore_index=True))


def evaluate_policies(policies: Sequence[Policy], envs: Mapping[str, BatchedAnesthesiaEnv],
                      dataset: pd.DataFrame, case_ids: Sequence[int], *,
                      reward_fn: RewardFn = gaussian_bis_reward, batch_size: int = 256,
                      env_seed: int = 0, progress: Progress | None = None) -> pd.DataFrame:
    """Human experience plus every policy on every env, for the same cases, as one frame.

    Args:
        policies: the policies (each is reset per batch, so one object serves every env).
        envs: env name (the frame's ``env`` column) -> env, e.g. ``{"learned": ..., "true": ...}``.
        dataset: the recorded cases (for the human-experience rows).
        case_ids: the test cases; every policy and env runs exactly these.
        reward_fn: the reward of the human rows (the envs carry their own).
        batch_size, env_seed: as :func:`rollout`.
        progress: ``progress(runs_done, runs_total)`` over policy x env runs.
    """
    ids = np.asarray(case_ids, dtype=np.int64)
    frames = [human_frame(dataset, ids, reward_fn=reward_fn)]
    total, done = len(policies) * len(envs), 0
    for name, env in envs.items():
        for pol in policies:
            frames.append(rollout(pol, env, ids, env_name=name, batch_size=batch_size,
                                  env_seed=env_seed))
            done += 1
            if progress is not None:
                progress(done, total)
    return concat_frames(frames)
