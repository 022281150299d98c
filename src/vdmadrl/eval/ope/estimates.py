"""OPE of every evaluated policy on the logged test cases: one row per policy and department.

:func:`ope_estimates` is what ``vdmadrl evaluate`` writes as ``ope.csv``. Per department of
the dataset:

* the behaviour model ``mu`` (:class:`~vdmadrl.eval.ope.behaviour.BehaviourModel`) is fitted
  on the **training** split's transitions and checked on the test split (its held-out
  log-loss, next to that of the uniform model);
* every policy is estimated on the **test** split's transitions (the held-out patients the
  rollouts are judged on): tree FQE (:func:`~vdmadrl.eval.ope.fitted_q.fqe`, value and per
  step, with ``support`` and ``init_support``) and per-decision WIS
  (:func:`~vdmadrl.eval.ope.importance.wis`, value and per step, ESS, cases followed);
* a sanity row ``"human"``: the recorded clinicians themselves. Its ``logged_value`` /
  ``logged_per_step`` are the recorded cases' CR and CR per step; its WIS is on-policy
  (target = behaviour, every ratio 1), so it equals the logged value exactly and checks the
  bookkeeping, not the behaviour model; its FQE evaluates the logged doses (the next logged
  level at each ``s'``), an on-policy FQE whose distance to the logged value is the
  regressor's own error where the support is complete.

One tree partition serves every policy of a department
(:func:`~vdmadrl.eval.ope.fitted_q.fit_tree_partition`): the structure depends on the logged
data and the seed only, so it is grown once, and two policies' FQE differ by their actions,
not by tree randomness. Per-step estimates are in the units of
:func:`vdmadrl.eval.stats.cr_per_step` (reward per 30-s step, in [0, 1]).

Every FQE number must be read with its support: a policy whose actions the records never
show near its states gets a confident number borrowed from the doses that were given
(:func:`~vdmadrl.eval.ope.fitted_q.fqe`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pandas as pd

from vdmadrl.eval.ope.behaviour import BehaviourModel
from vdmadrl.eval.ope.fitted_q import fit_tree_partition, fqe
from vdmadrl.eval.ope.importance import wis
from vdmadrl.eval.ope.logged import _logged, as_target_policy, on_own_observations
from vdmadrl.marl.losses import joint_index

__all__ = ["BEHAVIOUR_POLICY", "OPE_COLUMNS", "ope_estimates"]

log = logging.getLogger(__name__)

BEHAVIOUR_POLICY = "human"
"""The ``policy`` of the sanity row: the recorded clinicians (the rollouts' name for them)."""

OPE_COLUMNS: tuple[str, ...] = (
    "department", "policy", "method", "mixer", "mode", "seed", "n_cases", "n_transitions",
    "logged_value", "logged_per_step", "policy_match",
    "fqe_value", "fqe_per_step", "fqe_support", "fqe_init_support", "fqe_method",
    "wis_value", "wis_per_step", "wis_ess", "wis_n_followed",
    "behaviour_log_loss", "behaviour_log_loss_uniform",
)
"""The columns of :func:`ope_estimates` (and ``ope.csv``)."""


_NOT_ESTIMATED: dict[str, Any] = {
    "policy_match": np.nan, "fqe_value": np.nan, "fqe_per_step": np.nan,
    "fqe_support": np.nan, "fqe_init_support": np.nan, "fqe_method": "not estimated: own levels",
    "wis_value": np.nan, "wis_per_step": np.nan, "wis_ess": np.nan, "wis_n_followed": np.nan}
"""The estimates of a policy left out: one that acts on its run's own action levels
(:mod:`vdmadrl.sim.levels`), whose greedy levels are not the logged ones; a recurrent one
has its own ``fqe_method`` (:func:`_not_estimated`)."""


def _not_estimated(policy: Any) -> tuple[dict[str, Any], str] | None:
    """The NaN estimates and the logged reason for a policy that OPE cannot score, or None.

    * its run's own action levels (``policy.levels``): its greedy levels are not the logged
      ones;
    * recurrent agents (a learner with ``initial_hidden``,
      :class:`~vdmadrl.marl.recurrent.RecurrentLearner`): their action at a step depends on
      the hidden state of the case so far, while the target policy of FQE and WIS is a
      function of the logged row alone (it would start a case at every logged step).
    """
    if getattr(policy, "levels", None) is not None:
        return _NOT_ESTIMATED, ("it acts on the run's own action levels, not the simulator's "
                                "that the logged doses are mapped to")
    if hasattr(getattr(policy, "learner", None), "initial_hidden"):
        return ({**_NOT_ESTIMATED, "fqe_method": "not estimated: recurrent agent"},
                "its recurrent agents act on a hidden state of the case so far, and the "
                "estimators score a function of the logged step alone")
    return None


class _LoggedDoses:
    """The recorded clinicians as a target policy: at a logged ``(s, l)`` the logged level.

    Looked up by the exact bytes of the state row and previous levels, so ``s'`` of a
    transition (the next row's state, previous levels = this row's action) finds the next
    logged level. Where nothing was logged (the ``s'`` of a case's last step) the previous
    level is repeated.
    """

    def __init__(self, state: np.ndarray, last_actions: np.ndarray, actions: np.ndarray) -> None:
        self._table = {self._key(s, la): a for s, la, a in zip(
            np.asarray(state, np.float32), np.asarray(last_actions, np.int64),
            np.asarray(actions, np.int64), strict=True)}

    @staticmethod
    def _key(state_row: np.ndarray, last_row: np.ndarray) -> bytes:
        return state_row.tobytes() + last_row.tobytes()

    def __call__(self, state: np.ndarray, last_actions: np.ndarray) -> np.ndarray:
        state = np.asarray(state, np.float32)
        last = np.asarray(last_actions, np.int64)
        out = last.copy()
        for i, (s, la) in enumerate(zip(state, last, strict=True)):
            a = self._table.get(self._key(s, la))
            if a is not None:
                out[i] = a
        return out


def _logged_means(tr: Any) -> tuple[float, float, int]:
    """Mean over cases of the recorded CR and of CR / T_c, and the number of cases."""
    d = _logged(tr)
    cr = np.bincount(d.case_of_row, weights=d.reward, minlength=d.n_cases)
    return float(cr.mean()), float(np.mean(cr / d.case_horizon)), d.n_cases


def _policy_labels(policy: Any) -> dict[str, Any]:
    from vdmadrl.eval.metrics import method_label

    meta = policy.meta
    return {"policy": meta.name, "method": method_label(meta.name, meta.mixer, meta.mode),
            "mixer": meta.mixer, "mode": meta.mode, "seed": int(meta.seed)}


def _target_on(policy: Any, frame: pd.DataFrame, encoder: Any, test: Any) -> Any:
    """``policy`` as a target policy on the logged test transitions ``test`` of ``frame``: a
    run with extra agent inputs (``policy.inputs``) acts on its own observations of the logged
    rows, built as offline training builds them
    (:func:`~vdmadrl.sim.inputs.logged_observations`)."""
    inputs = getattr(policy, "inputs", None)
    if inputs is None or inputs.is_identity:
        return as_target_policy(policy)
    from vdmadrl.sim.inputs import with_logged_inputs

    own = with_logged_inputs(test, frame, encoder, inputs, split="test")
    return on_own_observations(policy, test, own.state, own.next_state)


def _department_rows(train: Any, test: Any, n_levels: int, policies: Sequence[Any], *,
                     random_state: int, n_trees: int, min_samples_leaf: int, floor: float,
                     progress: Callable[[int, int], None] | None, done: int, total: int,
                     target: Callable[[Any], Any] = as_target_policy
                     ) -> list[dict[str, Any]]:
    bm = BehaviourModel(n_levels, floor=floor).fit(train.state, train.last_actions,
                                                   train.actions)
    n_agents = test.actions.shape[1]
    common = {
        "n_transitions": len(test.reward),
        "behaviour_log_loss": bm.log_loss(test.state, test.last_actions, test.actions),
        "behaviour_log_loss_uniform": float(n_agents * np.log(n_levels)),
    }
    common["logged_value"], common["logged_per_step"], common["n_cases"] = _logged_means(test)
    mu = bm.predict_proba(test.state, test.last_actions)
    partition = fit_tree_partition(test, n_trees=n_trees, min_samples_leaf=min_samples_leaf,
                                   random_state=random_state)

    def estimate(pi: Any, proba: np.ndarray) -> dict[str, Any]:
        f = fqe(test, pi, partition=partition)
        w = wis(test, pi, proba)
        return {"policy_match": f.policy_match, "fqe_value": f.value,
                "fqe_per_step": f.per_step, "fqe_support": f.support,
                "fqe_init_support": f.init_support, "fqe_method": f.method,
                "wis_value": w.value, "wis_per_step": w.per_step, "wis_ess": w.ess,
                "wis_n_followed": w.n_followed}

    # the sanity row: target = behaviour, so every importance ratio is 1 (a one-hot mu,
    # floored only to pass the check of positive probabilities)
    onehot = np.full((len(test.reward), n_levels**n_agents), 1e-12)
    onehot[np.arange(len(test.reward)), joint_index(test.actions, n_levels)] = 1.0
    rows = [{"policy": BEHAVIOUR_POLICY, "method": BEHAVIOUR_POLICY, "mixer": "", "mode": "",
             "seed": -1, **common,
             **estimate(_LoggedDoses(test.state, test.last_actions, test.actions), onehot)}]
    for policy in policies:
        t0 = time.perf_counter()
        left_out = _not_estimated(policy)
        if left_out is not None:
            # no row of its own actions to compare with the logged ones
            log.warning("OPE of %s: left out (NaN row): %s", policy.meta.name, left_out[1])
            rows.append({**_policy_labels(policy), **common, **left_out[0]})
        else:
            rows.append({**_policy_labels(policy), **common,
                         **estimate(target(policy), mu)})
        log.info("OPE of %s: %.2f s", policy.meta.name, time.perf_counter() - t0)
        done += 1
        if progress is not None:
            progress(done, total)
    return rows


def ope_estimates(dataset: pd.DataFrame, sim: Any, policies: Sequence[Any], *, seed: int = 0,
                  n_trees: int = 100, min_samples_leaf: int = 5, floor: float = 1e-3,
                  progress: Callable[[int, int], None] | None = None) -> pd.DataFrame:
    """FQE and WIS of every policy on each department's logged test transitions.

    Args:
        dataset: the prepared dataset (``split`` and ``department`` columns; the frame
            :func:`vdmadrl.data.dataset.load_dataset` gives), training and test cases.
        sim: anything with the simulator's ``encoder`` and ``levels`` (a
            :func:`~vdmadrl.sim.simulator.load_simulator` result): the agents' state
            encoding and action levels, so the transitions are the ones offline training sees.
        policies: trained policies with ``meta`` (a
            :class:`~vdmadrl.eval.policies.PolicyMeta`) that
            :func:`~vdmadrl.eval.ope.logged.as_target_policy` accepts
            (:class:`~vdmadrl.eval.policies.GreedyAgentPolicy`). A run trained with extra
            agent inputs (its ``inputs``) acts on its own observations of the logged rows
            (:func:`~vdmadrl.eval.ope.logged.on_own_observations`); the behaviour model and
            the FQE partition stay on the logged encoded state, shared by every policy. A
            policy with its run's own action levels (``policy.levels``,
            :mod:`vdmadrl.sim.levels`) is not estimated: its row has NaN estimates (and a
            logged warning), because the logged actions are the simulator's levels and
            mapping its doses onto them, and the logged previous levels onto its own, would
            estimate another policy. Nor is a run of recurrent agents
            (``LearnerConfig.agent = "gru"``; ``fqe_method`` "not estimated: recurrent
            agent"): the estimators' target policy is a function of the logged step, and
            scoring the agents from a zero hidden state at every step would score another
            policy.
        seed: the forest's seed is ``child_seed(seed, "ope/fqe")``; the behaviour model is
            deterministic.
        n_trees, min_samples_leaf: FQE's extra-trees averager. The default 100 trees: on
            the smoke preset's test cases the spread of a policy's FQE per step over forest
            seeds was about 0.013 with 20 trees, 0.007 with 50 and 0.004 with 100. Cost on
            one core, the partition grown once per department: most of it the backups,
            one per step of the longest case; 5.7 s per policy at the paper's size
            (``benchmarks/ope.py``: 38,531 transitions, 499 backups).
        floor: the behaviour model's probability floor (each per-step ratio <= ~1/floor).
        progress: ``progress(done, total)`` over the policies of all departments.

    Returns:
        One row per department and policy, the sanity row :data:`BEHAVIOUR_POLICY` first,
        columns :data:`OPE_COLUMNS`. ``value`` columns are in CR's units (sum of rewards
        over a case), ``per_step`` ones per 30-s step; WIS is NaN with ESS 0 where no test
        case follows the policy to its end (the usual outcome for a greedy policy over
        hundreds of steps).
    """
    from vdmadrl.seeds import child_seed
    from vdmadrl.sim.spaces import transitions_from_dataset

    missing = [c for c in ("split", "department") if c not in dataset.columns]
    if missing:
        raise ValueError(f"dataset lacks columns {missing}")
    random_state = child_seed(seed, "ope/fqe")
    departments = sorted(dataset["department"].unique())
    rows: list[dict[str, Any]] = []
    for i, dep in enumerate(departments):
        d = dataset[dataset["department"] == dep]
        splits = set(d["split"])
        if not {"train", "test"} <= splits:
            log.warning("OPE: department %s has no %s cases; left out", dep,
                        " and ".join(sorted({"train", "test"} - splits)))
            continue
        train = transitions_from_dataset(d, sim.encoder, sim.levels, split="train")
        test = transitions_from_dataset(d, sim.encoder, sim.levels, split="test")
        rows += [{"department": dep, **r} for r in _department_rows(
            train, test, sim.levels.n_levels, policies, random_state=random_state,
            n_trees=n_trees, min_samples_leaf=min_samples_leaf, floor=floor,
            progress=progress, done=i * len(policies), total=len(departments) * len(policies),
            target=lambda pol, d=d, test=test: _target_on(pol, d, sim.encoder, test))]
    return pd.DataFrame(rows, columns=list(OPE_COLUMNS))
