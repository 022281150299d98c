"""Off-policy evaluation (OPE) of a greedy joint dosing policy from logged transitions alone.

A trained pair of agents is a deterministic policy ``pi(s, l) -> a`` over joint dose levels
(``s`` the encoded state, ``l`` the agents' previous levels). These estimators say what
``pi`` would score on the *recorded* patients without simulating them, so they do not
share the learned patient model's errors:

* :func:`fqe` / :func:`fqe_tabular`: fitted Q evaluation (Le, Voloshin & Yue, ICML 2019,
  arXiv:1903.08738): ``Q_h = regress(r + gamma Q_{h-1}(s', pi(s')))``, value = the mean over
  the cases' first states of ``Q(s_0, pi(s_0))``.
* :func:`wis`: per-decision weighted importance sampling (Precup, Sutton & Singh, ICML
  2000) with a fitted behaviour model (:class:`BehaviourModel`) and its effective sample
  size (Kish 1965; :func:`effective_sample_size`).
* :func:`as_target_policy`: a :class:`~vdmadrl.eval.policies.GreedyAgentPolicy`, a
  :class:`~vdmadrl.marl.learner.Learner` or a plain function as ``pi``;
  :func:`on_own_observations`: a run trained with extra agent inputs
  (:mod:`vdmadrl.sim.inputs`) acting on its own observations of the logged rows.

Modules (this package re-exports their public names):

* :mod:`~vdmadrl.eval.ope.logged`: the data check and the target-policy adapter (the joint
  levels are numbered by :func:`vdmadrl.marl.losses.joint_index`, handed on here);
* :mod:`~vdmadrl.eval.ope.fitted_q`: FQE, with tree and tabular averagers;
* :mod:`~vdmadrl.eval.ope.behaviour`: the behaviour model ``mu`` of the logged dose levels;
* :mod:`~vdmadrl.eval.ope.importance`: per-decision WIS and the effective sample size;
* :mod:`~vdmadrl.eval.ope.estimates`: every evaluated policy on the logged test cases (``ope.csv``);
* :mod:`~vdmadrl.eval.ope.reporting`: the report's OPE section (not re-exported).

Data: a :class:`vdmadrl.sim.spaces.Transitions` (or any object with its attributes
``state, actions, last_actions, reward, next_state, terminated, truncated, caseid, step``),
rows in (caseid, step) order. A *case* is one caseid; its horizon is ``T_c = last step + 1
- first step``, the number of steps a rollout runs it for (:mod:`vdmadrl.eval.rollout`).
The logged actions are the nearest levels of the recorded doses (the clinicians dosed
continuously) while ``s'`` follows the recorded dose: the same approximation as offline
training, and the behaviour model is a model of those levels.

What is estimated, and how it compares with CR
----------------------------------------------
The report's CR is the undiscounted sum of rewards over a case of T_c steps. With the
defaults (``gamma=1``, ``horizon="case"``) both estimators target exactly that: the mean
over cases of ``sum_{t < T_c} r_t`` under ``pi`` (``value``), and the mean over cases of
that sum divided by ``T_c`` (``per_step``, comparable to
:func:`vdmadrl.eval.stats.cr_per_step`, in [0, 1] for the paper's reward). FQE gets the
finite horizon by iterating exactly ``T_c`` backups from ``Q_0 = 0`` (finite-horizon FQE)
instead of discounting: with gamma = 1 a general regressor (a neural net) compounds its
errors over hundreds of backups, but the regressors here are *averagers* (every
prediction is a weighted mean of targets with non-negative weights summing to one;
Gordon, ICML 1995), so each backup is a non-expansion and the error after h backups is
at most the sum of the h per-backup errors, with no blow-up. ``gamma < 1`` with
``horizon=None`` gives the discounted infinite-horizon value instead (iterated to
convergence); its ``per_step`` is ``(1 - gamma) * value``, a discounted average that weighs
the first ``1 / (1 - gamma)`` steps (induction) most, so it is *not* the same number as
CR per step. In general ``per_step = value_c / sum_{t < H_c} gamma^t`` averaged over cases.

Time limits. ``terminated`` (never true in anesthesia) stops the bootstrap. ``truncated``
(a case's last recorded step, a time limit) does not: its ``s'`` is a real state and the
Bellman target still uses ``Q(s', pi(s'))``; the horizon is set by the backup count, not by
where the logging stopped (Pardo et al., "Time limits in RL", ICML 2018; the project's TD
target does the same, :func:`vdmadrl.marl.losses.td_target`).

The previous action
-------------------
In a rollout ``pi`` sees its *own* previous levels; logged data has the clinician's.
Neither estimator needs an approximation for it:

* FQE fits ``Q(s, l, a)`` (the tree path has ``l`` as features) and bootstraps with
  ``pi(s', l' = a)`` where ``a`` is the logged action of the transition: the action taken
  just before ``s'`` *is* the previous action ``pi`` sees at ``s'`` when it continues
  from ``(s, a)``. A case starts from ``(s_0, l_0)`` as logged, ``l_0 =``
  :data:`~vdmadrl.sim.spaces.NO_PREVIOUS_ACTION` as in the rollouts.
* WIS gives a case zero weight from its first step where the logged action differs from
  ``pi``'s; on every step that still has weight, all earlier logged actions were ``pi``'s,
  so the logged previous levels are ``pi``'s own.

The one approximation: after a gap in a recorded case the transitions restart with
``l = NO_PREVIOUS_ACTION`` (:func:`~vdmadrl.sim.spaces.transitions_from_dataset`), while
a rollout runs through the gap with ``pi``'s own last levels.

Example:
    >>> import numpy as np
    >>> from types import SimpleNamespace
    >>> # one-step cases with one agent of 2 levels: level 1 pays 1, level 0 pays 0
    >>> a = np.array([[0], [1], [1], [0]])
    >>> data = SimpleNamespace(
    ...     state=np.zeros((4, 1), np.float32), actions=a, last_actions=np.zeros_like(a),
    ...     reward=a[:, 0].astype(float), next_state=np.zeros((4, 1), np.float32),
    ...     terminated=np.ones(4, bool), truncated=np.ones(4, bool),
    ...     caseid=np.arange(4), step=np.zeros(4, int))
    >>> always_1 = lambda state, last: np.ones((len(state), 1), np.int64)
    >>> fqe_tabular(data, always_1).value
    1.0
    >>> w = wis(data, always_1, np.full((4, 2), 0.5))
    >>> w.value, w.ess
    (1.0, 2.0)
"""

from vdmadrl.eval.ope.behaviour import BehaviourModel, fit_behaviour_model
from vdmadrl.eval.ope.estimates import OPE_COLUMNS, ope_estimates
from vdmadrl.eval.ope.fitted_q import FQEResult, TreePartition, fit_tree_partition, fqe, fqe_tabular
from vdmadrl.eval.ope.importance import WISResult, effective_sample_size, wis
from vdmadrl.eval.ope.logged import (
    Horizon,
    TargetPolicy,
    as_target_policy,
    on_own_observations,
)
from vdmadrl.marl.losses import joint_index  # the joint levels' numbering, handed on

__all__ = [
    "OPE_COLUMNS",
    "BehaviourModel",
    "FQEResult",
    "Horizon",
    "TargetPolicy",
    "TreePartition",
    "WISResult",
    "as_target_policy",
    "effective_sample_size",
    "fit_behaviour_model",
    "fit_tree_partition",
    "fqe",
    "fqe_tabular",
    "joint_index",
    "on_own_observations",
    "ope_estimates",
    "wis",
]
