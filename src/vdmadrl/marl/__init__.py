"""Value-decomposition multi-agent RL: two agents (propofol, remifentanil), seven mixers.

Modules (import them directly; nothing is imported or run here):

* :mod:`~vdmadrl.marl.registry`: the mixer registry (key, class, label), torch-free;
* :mod:`~vdmadrl.marl.mixers`: one file per mixer over the ``Mixer`` base, ``make_mixer``;
* :mod:`~vdmadrl.marl.networks`: per-agent Q networks (state + own last action);
* :mod:`~vdmadrl.marl.losses`: TD targets, WQMIX weights, QTRAN penalties, CQL, BCQ;
* :mod:`~vdmadrl.marl.learner`: ``Learner`` (a run's model) and ``td_loss``, the only TD logic;
* :mod:`~vdmadrl.marl.core`: ``LearnerCore``, one optimiser step for ``R >= 1`` runs;
* :mod:`~vdmadrl.marl.buffer`: ``TransitionBatch``, ``ReplayBuffer`` (n-step, prioritized),
  ``TransitionSet``;
* :mod:`~vdmadrl.marl.online`: online training, the paper's Algorithm 1 on B cases at a time;
* :mod:`~vdmadrl.marl.offline`: offline training from the recorded transitions;
* :mod:`~vdmadrl.marl.recurrent`: GRU agents (``LearnerConfig.agent = "gru"``);
* :mod:`~vdmadrl.marl.sequences`: chunked episode replay with burn-in for GRU agents;
* :mod:`~vdmadrl.marl.train`: ``run_training`` and ``run_training_stacked``: files, resume;
* :mod:`~vdmadrl.marl.value_check`: Q_tot at a case's start against the return it earns;
* :mod:`~vdmadrl.marl.config`: the frozen ``TrainConfig`` and its parts, every default;
* :mod:`~vdmadrl.marl.games`: matrix games, the two-step game, a toy batched env;
* :mod:`~vdmadrl.marl.reference`: d3rlpy's single-agent learners over the joint action.
"""
