"""Value-decomposition multi-agent RL: two agents (propofol, remifentanil), seven mixers.

Modules (import them directly; nothing is imported or run here):

* :mod:`~vdmadrl.marl.mixers`: ``MIXERS`` registry (vdn, qmix, cw_qmix, ow_qmix, qplex,
  qtran, qatten), ``make_mixer``, the ``Mixer`` base class;
* :mod:`~vdmadrl.marl.networks`: per-agent Q networks (state + own last action);
* :mod:`~vdmadrl.marl.losses`: TD targets, WQMIX weights, QTRAN penalties, joint CQL;
* :mod:`~vdmadrl.marl.learner`: ``Learner`` (a run's model) and ``td_loss``, the only TD
  logic; ``update(batch)`` steps it through the learner core;
* :mod:`~vdmadrl.marl.core`: ``StackedLearner``, the learner core of ``R >= 1`` runs (one
  optimiser step with per-run clipping, targets, BCQ, persistence; on CPU or a GPU);
* :mod:`~vdmadrl.marl.buffer`: ``TransitionBatch``, ``ReplayBuffer``, ``TransitionSet``;
* :mod:`~vdmadrl.marl.online` / :mod:`~vdmadrl.marl.offline`: the two training loops (for
  ``R >= 1`` runs);
* :mod:`~vdmadrl.marl.train`: ``run_training`` / ``run_training_stacked`` (files,
  checkpoints, resume, the value check);
* :mod:`~vdmadrl.marl.config`: the frozen configs; :mod:`~vdmadrl.marl.games`: matrix
  games, the two-step game and a toy batched env with known answers.
"""
