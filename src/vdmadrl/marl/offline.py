"""Offline training from recorded clinical transitions (the paper's offline mode).

The loop is written once, for the ``R >= 1`` runs of a learner core
(:func:`train_offline_stacked`); :func:`train_offline` is its ``R = 1`` case.

Transitions ``(s, u, r, s')`` come from the dataset's trajectories with the recorded doses
mapped to the nearest action levels (``vdmadrl.sim.features`` builds the arrays). Each
gradient step draws a uniform minibatch (with replacement) and calls
:meth:`Learner.update`: the MSE TD loss of the chosen mixer, with the same double-Q targets
as online training.

Plain offline Q-learning over-estimates dose pairs the clinicians never gave (the bootstrap
maximises over them and nothing corrects it; ``docs/references.md`` §R1).
``LearnerConfig.cql_alpha > 0`` adds a joint CQL penalty on Q_tot over every (propofol,
remifentanil) pair; ``0`` (the default) reproduces the paper.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from vdmadrl.marl.buffer import TransitionSet
from vdmadrl.marl.config import OfflineConfig
from vdmadrl.marl.core import LearnerCore
from vdmadrl.marl.learner import Learner
from vdmadrl.marl.recurrent import RecurrentLearner, check_data
from vdmadrl.marl.sequences import SequenceSet

__all__ = ["train_offline", "train_offline_stacked"]


def train_offline_stacked(transitions: TransitionSet | SequenceSet
                          | Sequence[TransitionSet | SequenceSet],
                          learner: LearnerCore, config: OfflineConfig, *,
                          rngs: Sequence[np.random.Generator],
                          on_update: Callable[[int, dict[str, float]], None] | None = None,
                          ) -> LearnerCore:
    """Train every run of the learner core until its ``n_updates`` reaches
    ``config.n_updates`` (so a restored run resumes): each run draws its minibatches from its
    own ``rngs[r]`` (and its own transitions when a sequence is given).

    ``on_update(run, metrics)`` is called after each step of each run (metrics plus
    ``update``).
    """
    r = learner.n_runs
    sets = list(transitions) if isinstance(transitions, Sequence) else [transitions] * r
    if len(sets) != r or len(rngs) != r:
        raise ValueError(f"need one transition set (or one for all) and one rng per run ({r})")
    for ts in sets:
        check_data(learner.config, ts)
        if ts.n_agents != learner.n_agents or ts.state_dim != learner.state_dim:
            raise ValueError(f"transitions have {ts.n_agents} agents and state dim {ts.state_dim}; "
                             f"learner expects {learner.n_agents} and {learner.state_dim}")
        if ts.max_action >= learner.n_actions:
            raise ValueError(f"transitions contain action index {ts.max_action} but the "
                             f"learner has {learner.n_actions} levels")
    while (learner.n_updates < config.n_updates).any():
        batches = [sets[i].sample(config.batch_size, rngs[i])
                   if learner.n_updates[i] < config.n_updates else None for i in range(r)]
        metrics = learner.update(batches)
        if on_update is not None:
            for i, m in enumerate(metrics):
                if m is not None:
                    on_update(i, {"update": int(learner.n_updates[i]), **m})
    return learner


def train_offline(transitions: TransitionSet | SequenceSet, learner: Learner | RecurrentLearner,
                  config: OfflineConfig, *, rng: np.random.Generator,
                  on_update: Callable[[dict[str, float]], None] | None = None
                  ) -> Learner | RecurrentLearner:
    """:func:`train_offline_stacked` for one run: train until ``learner.n_updates ==
    config.n_updates`` (so a restored learner resumes).

    Args:
        transitions: the offline data.
        learner: updated in place.
        config: number of updates and batch size.
        rng: the replay generator (its state advances; save it to resume).
        on_update: called after each gradient step with its metrics plus ``update``.
    Returns:
        ``learner``.
    """
    train_offline_stacked(transitions, learner.alone(), config, rngs=[rng],
                          on_update=None if on_update is None else lambda _, m: on_update(m))
    return learner
