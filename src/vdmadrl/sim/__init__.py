"""Patient models and the anesthesia environment.

Modules (import them directly; nothing is imported here, so ``import vdmadrl.sim`` stays cheap):

* :mod:`~vdmadrl.sim.base`: the :class:`~vdmadrl.sim.base.PatientModel` contract (scikit-learn);
* :mod:`~vdmadrl.sim.forest`: the paper's random forest;
* :mod:`~vdmadrl.sim.flatforest`: its fast inference (flat arrays + numba);
* :mod:`~vdmadrl.sim.baselines`: the seven baselines (GBR, XGB, SVR, GRU, Transformer, ..., PK/PD);
* :mod:`~vdmadrl.sim.registry`: model name -> class;
* :mod:`~vdmadrl.sim.io`: saving and loading fitted models without pickles;
* :mod:`~vdmadrl.sim.features`: the model's inputs and targets, shared by env and dataset;
* :mod:`~vdmadrl.sim.spaces`: the agents' side: state encoder, action levels, transitions;
* :mod:`~vdmadrl.sim.reward`: the BIS reward and variants;
* :mod:`~vdmadrl.sim.pump`: the pump's display (nominal CP/CE stepped with the doses);
* :mod:`~vdmadrl.sim.dynamics`: what moves B patients one step (a model, a true patient);
* :mod:`~vdmadrl.sim.env`: the batched env and the PettingZoo ``ParallelEnv``;
* :mod:`~vdmadrl.sim.simulator`: a fitted simulator on disk (model, encoder, levels);
* :mod:`~vdmadrl.sim.compare`: fit and compare the models (paper Tables I/II, Figs. 5-7);
* :mod:`~vdmadrl.sim.training`: a run's training env and transitions, composed in one place;
* :mod:`~vdmadrl.sim.inputs`: extra agent inputs (BIS error, integral, slope, time, stacks);
* :mod:`~vdmadrl.sim.levels`: a run's own action levels (another K, or mL per kg);
* :mod:`~vdmadrl.sim.randomized`: domain randomization on the physiology engine;
* :mod:`~vdmadrl.sim.uncertainty`: ensembles, their disagreement, MOPO and MOReL;
* :mod:`~vdmadrl.sim.shaping`: the action-change penalty on the training reward;
* :mod:`~vdmadrl.sim.toy`: a small toy cohort for tests and benchmarks.
"""
