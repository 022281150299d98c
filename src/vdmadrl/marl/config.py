"""Frozen configuration dataclasses for the MARL stage; every default lives here.

A preset overrides these defaults, CLI flags override the preset (the lead wires both);
:func:`config_from_dict` rebuilds a config from the JSON written next to every run and
rejects unknown keys.

References for the defaults: pymarl / EPyMARL (Adam 5e-4, gamma 0.99, grad-norm clip 10,
hard target update every 200 gradient steps), the WQMIX paper (alpha = 0.1), QTRAN-base
(L_td + 1.0 L_opt + 0.1 L_nopt) and the VD-MADRL paper (epsilon = max(0.1, 0.8 - 0.01 t)).
Sources: ``docs/references.md`` §M1-M3.
"""

from __future__ import annotations

import dataclasses
import re
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Literal

from vdmadrl.checks import positive as _positive
from vdmadrl.checks import within
from vdmadrl.seeds import MAX_SEED
from vdmadrl.sim.inputs import AGENT_INPUTS, InputsConfig
from vdmadrl.sim.training import ENV_SOURCES, MAX_ENSEMBLE, MAX_LEVELS, TrainEnvConfig

__all__ = [
    "AGENT_INPUTS",
    "ENV_SOURCES",
    "MAX_BATCH",
    "MAX_ENSEMBLE",
    "MAX_LEVELS",
    "MAX_UPDATES",
    "MAX_WIDTH",
    "RECURRENT_OPTIONS",
    "InputsConfig",
    "LearnerConfig",
    "OfflineConfig",
    "OnlineConfig",
    "TrainConfig",
    "TrainEnvConfig",
    "config_from_dict",
    "config_to_dict",
    "within",
]


MAX_WIDTH = 8192
"""The widest hidden layer a config may ask for (the paper's: 64)."""
MAX_UPDATES = 100_000_000
"""The largest budget of gradient steps (offline; online: epochs x cases x updates per case is
bounded through its factors); the paper's offline budget is 20,000."""
MAX_BATCH = 65_536
"""The largest minibatch (transitions or chunks; the paper's: 128)."""
MAX_BUFFER = 10_000_000
"""The largest replay buffer in transitions (the default: 200,000)."""


RECURRENT_OPTIONS: frozenset[str] = frozenset({
    "mixer", "mixer_kwargs", "agent_hidden", "share_agent_params", "agent", "rnn_hidden",
    "sequence_length", "burn_in", "n_actions_per_agent", "gamma", "optimizer", "lr",
    "adam_eps", "rmsprop_alpha", "rmsprop_eps", "grad_clip_norm", "double_q",
    "target_update_interval", "target_tau", "wqmix_alpha", "qtran_opt_weight",
    "qtran_nopt_weight", "cql_alpha", "max_joint_actions"})
"""The :class:`LearnerConfig` fields that the GRU agents
(:class:`~vdmadrl.marl.recurrent.RecurrentLearner`) implement (``agent_hidden`` is unused:
``rnn_hidden`` sets their width). With ``agent="gru"`` every other field (``bcq_threshold``,
``bcq_hidden``, and any option added later until the GRU learner implements it) must keep
its default: the config is refused, never run with the option silently ignored."""


@dataclass(frozen=True)
class LearnerConfig:
    """Networks, mixer and the TD update (one config for every mixer)."""

    mixer: str = "qmix"
    """Registry key: vdn, qmix, cw_qmix, ow_qmix, qplex, qtran, qatten."""
    mixer_kwargs: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments of the mixer class (e.g. ``{"embed_dim": 32}``); unknown keys are
    an error when the mixer is built."""
    agent_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of each agent's Q MLP (ReLU)."""
    share_agent_params: bool = False
    """False (default): one network per drug. True: one network with a one-hot agent id."""
    agent: Literal["mlp", "gru"] = "mlp"
    """``"mlp"`` (the paper): feed-forward agents on the current step, trained on single
    transitions. ``"gru"``: recurrent agents (fc, GRUCell, fc as pymarl's RNN agent) trained
    on chunks of episodes (:mod:`vdmadrl.marl.recurrent`); ``agent_hidden`` is then unused."""
    rnn_hidden: int = 64
    """``"gru"``: width of the fc layer and of the GRU hidden state (pymarl: 64)."""
    sequence_length: int = 32
    """``"gru"``: steps per replayed chunk of an episode (32 steps = 16 min), burn-in
    included; a minibatch holds ``batch_size`` chunks."""
    burn_in: int = 8
    """``"gru"``: the first steps of a chunk that starts inside an episode only warm up the
    hidden state (no loss, no gradient; R2D2). A chunk at an episode's start has none: its
    zero initial state is exact. Must be < ``sequence_length``."""
    n_actions_per_agent: tuple[int, ...] | None = None
    """Number of valid action levels of each agent when they differ; actions are padded to
    the largest and the padding is masked in every max/argmax. None: all agents use all."""
    gamma: float = 0.99
    """Discount per 30-s step."""
    n_step: int = 1
    """Steps of the TD target's return (1: the paper's one-step target). ``n > 1``: the
    ``n``-step return ``sum_{k<h} gamma^k r_{t+k} + gamma^h (1 - terminated) Q_target(s_{t+h},
    u')`` with ``h = min(n, steps left in the case)`` (at a case's end a time limit still
    bootstraps, with ``gamma^h``); online replay holds ``n``-step transitions
    (:class:`~vdmadrl.marl.buffer.NStepReplayBuffer`), offline data are made ``n``-step per
    case (:meth:`~vdmadrl.marl.buffer.TransitionSet.from_transitions`). Feed-forward agents
    only. The transitions come from the behaviour policy of the time (epsilon-greedy, the
    record), uncorrected: the bias that Rainbow (Hessel et al. 2018) and R2D2 (Kapturowski
    et al. 2019, n = 5) accept for the faster propagation of the value."""
    optimizer: Literal["adam", "rmsprop"] = "adam"
    lr: float = 5e-4
    adam_eps: float = 1e-8
    rmsprop_alpha: float = 0.99
    rmsprop_eps: float = 1e-5
    grad_clip_norm: float = 10.0
    """L2 norm clip over all trained parameters (agents, mixer, central Q, Q_jt, V_jt)."""
    double_q: bool = True
    """Select the next greedy action with the online agents, evaluate it with the targets."""
    target_update_interval: int = 200
    """Hard copy of the target networks every this many gradient steps (if target_tau is None)."""
    target_tau: float | None = None
    """Polyak coefficient applied after every gradient step; None = hard updates."""
    wqmix_alpha: float = 0.1
    """Weight of the down-weighted joint actions in CW-/OW-QMIX (the paper's alpha, ``w`` in
    the wqmix code)."""
    qtran_opt_weight: float = 1.0
    qtran_nopt_weight: float = 0.1
    cql_alpha: float = 0.0
    """Weight of the joint CQL penalty logsumexp_u Q_tot(s,u) - Q_tot(s,u_data); 0 = the
    paper's plain TD loss."""
    max_joint_actions: int = 4096
    """Guard for enumerating the K**N joint actions (CQL penalty, joint Q tables)."""
    bcq_threshold: float | None = None
    """Discrete BCQ (Fujimoto et al. 2019, "Benchmarking batch deep RL algorithms on Atari"):
    tau in [0, 1]. A behaviour model per agent, pi_b(u_i | s), learns the recorded actions by
    cross-entropy; only levels with ``pi_b(u|s) / max_u pi_b(u|s) >= tau`` may be chosen by
    the TD target's argmax and by :meth:`~vdmadrl.marl.learner.Learner.greedy_actions`.
    None: no behaviour model, the paper's learner (0 trains one but filters nothing)."""
    bcq_hidden: tuple[int, ...] = (64,)
    """Hidden widths of each agent's behaviour model (ReLU; used when bcq_threshold is set)."""
    bcq_last_action: bool = True
    """True: the behaviour model sees the agent's previous level, as the Q agents do. False:
    the state alone (its previous-level input is always "none"), so that its support at a
    state does not depend on the level just given (a clinician's habit of holding the last
    rate, which after a level-0 start allows only level 0; docs/robust)."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {self.gamma}")
        if self.optimizer not in ("adam", "rmsprop"):
            raise ValueError(f"optimizer must be 'adam' or 'rmsprop', got {self.optimizer!r}")
        for name in ("lr", "grad_clip_norm", "adam_eps", "rmsprop_eps"):
            _positive(name, getattr(self, name))
        if not 0.0 <= self.rmsprop_alpha <= 1.0:
            raise ValueError(f"rmsprop_alpha must be in [0, 1], got {self.rmsprop_alpha}")
        if self.max_joint_actions < 1:
            raise ValueError(f"max_joint_actions must be >= 1, got {self.max_joint_actions}")
        if self.target_update_interval < 1:
            raise ValueError(
                f"target_update_interval must be >= 1, got {self.target_update_interval}"
            )
        if self.target_tau is not None and not 0.0 < self.target_tau <= 1.0:
            raise ValueError(f"target_tau must be in (0, 1] or None, got {self.target_tau}")
        if not 0.0 <= self.wqmix_alpha <= 1.0:
            raise ValueError(f"wqmix_alpha must be in [0, 1], got {self.wqmix_alpha}")
        for name in ("cql_alpha", "qtran_opt_weight", "qtran_nopt_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if any(h < 1 for h in self.agent_hidden):
            raise ValueError(f"agent_hidden widths must be >= 1, got {self.agent_hidden}")
        if self.bcq_threshold is not None and not 0.0 <= self.bcq_threshold <= 1.0:
            raise ValueError(f"bcq_threshold must be in [0, 1] or None, got {self.bcq_threshold}")
        if any(h < 1 for h in self.bcq_hidden):
            raise ValueError(f"bcq_hidden must be widths >= 1, got {self.bcq_hidden}")
        if self.n_actions_per_agent is not None and any(k < 1 for k in self.n_actions_per_agent):
            raise ValueError(f"n_actions_per_agent must be >= 1, got {self.n_actions_per_agent}")
        if self.agent not in ("mlp", "gru"):
            raise ValueError(f"agent must be 'mlp' or 'gru', got {self.agent!r}")
        for name in ("rnn_hidden", "sequence_length"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.burn_in < self.sequence_length:
            raise ValueError(f"burn_in must be in [0, sequence_length={self.sequence_length}), "
                             f"got {self.burn_in}")
        for name in ("agent_hidden", "bcq_hidden"):
            for h in getattr(self, name):
                within(f"{name} widths", h, 1, MAX_WIDTH)
        within("rnn_hidden", self.rnn_hidden, 1, MAX_WIDTH)
        within("sequence_length", self.sequence_length, 1, 100_000)
        within("target_update_interval", self.target_update_interval, 1, MAX_UPDATES)
        within("max_joint_actions", self.max_joint_actions, 1, 1_000_000)
        within("n_step", self.n_step, 1, 1000)
        for k in self.n_actions_per_agent or ():
            within("n_actions_per_agent", k, 1, MAX_LEVELS)
        if self.agent == "gru":
            for f in dataclasses.fields(self):
                default = (f.default_factory() if f.default is dataclasses.MISSING  # type: ignore[misc]
                           else f.default)
                if f.name not in RECURRENT_OPTIONS and getattr(self, f.name) != default:
                    raise ValueError(f"{f.name}={getattr(self, f.name)!r} is not implemented for "
                                     f"agent='gru' (RecurrentLearner); keep the default "
                                     f"{default!r} or use agent='mlp'")


@dataclass(frozen=True)
class OnlineConfig:
    """The paper's Algorithm 1 (online training in the patient-model env)."""

    n_epochs: int = 1
    """Passes over the training cases."""
    shuffle_cases: bool = True
    """Shuffle the case order each epoch (seeded); False keeps the given order."""
    batch_size: int = 128
    """Transitions per gradient step."""
    updates_per_case: int = 16
    """Gradient steps after each finished case (a round of B cases gives B times this)."""
    buffer_capacity: int = 200_000
    """Replay capacity in transitions (oldest overwritten)."""
    learning_starts: int = 128
    """No update until the buffer holds this many transitions."""
    epsilon_schedule: Literal["per_step", "per_episode"] = "per_step"
    """per_step (the paper): eps(t) = max(eps_min, eps_start - eps_decay * t) with t the time
    step within the case; with the defaults it reaches 0.1 after 70 steps (35 min of a case),
    so most of every case runs at eps = 0.1. per_episode: t is the index of the case."""
    epsilon_start: float = 0.8
    epsilon_decay: float = 0.01
    epsilon_min: float = 0.1
    priority_alpha: float = 0.0
    """Prioritized replay (Schaul et al. 2016, proportional): 0 (the paper) samples the
    buffer uniformly; ``> 0`` draws transition ``i`` with probability ``p_i^alpha / sum_j
    p_j^alpha``, ``p_i`` its last ``|Q_tot - y| + priority_eps``, and weights its loss by the
    importance weight ``(n P(i))^-priority_beta`` over the batch's largest
    (:class:`~vdmadrl.marl.buffer.ReplayBuffer`; Schaul et al.'s alpha 0.6, beta 0.4 -> 1;
    here beta is constant). Feed-forward agents only."""
    priority_beta: float = 0.4
    """Exponent of the importance weights (1: the sampling bias fully corrected)."""
    priority_eps: float = 1e-3
    """Added to ``|Q_tot - y|``: no transition's chance is 0."""

    def __post_init__(self) -> None:
        for name in ("n_epochs", "batch_size", "buffer_capacity"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("updates_per_case", "learning_starts"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.epsilon_schedule not in ("per_step", "per_episode"):
            raise ValueError(
                f"epsilon_schedule must be 'per_step' or 'per_episode', got {self.epsilon_schedule!r}"
            )
        for name in ("epsilon_start", "epsilon_min"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if not self.epsilon_decay >= 0:
            raise ValueError(f"epsilon_decay must be >= 0, got {self.epsilon_decay}")
        within("priority_alpha", self.priority_alpha, 0.0, 10.0)
        within("priority_beta", self.priority_beta, 0.0, 1.0)
        if not self.priority_eps > 0:
            raise ValueError(f"priority_eps must be > 0, got {self.priority_eps}")
        within("n_epochs", self.n_epochs, 1, 100_000)
        within("updates_per_case", self.updates_per_case, 0, 100_000)
        within("batch_size", self.batch_size, 1, MAX_BATCH)
        within("buffer_capacity", self.buffer_capacity, 1, MAX_BUFFER)
        within("learning_starts", self.learning_starts, 0, MAX_BUFFER)


@dataclass(frozen=True)
class OfflineConfig:
    """Offline training from recorded clinical transitions."""

    n_updates: int = 20_000
    """Gradient steps."""
    batch_size: int = 128
    """Transitions per gradient step (uniform with replacement)."""

    def __post_init__(self) -> None:
        if self.n_updates < 0:
            raise ValueError(f"n_updates must be >= 0, got {self.n_updates}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        within("n_updates", self.n_updates, 0, MAX_UPDATES)
        within("batch_size", self.batch_size, 1, MAX_BATCH)


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run needs; written as ``config.json`` next to its results."""

    mode: Literal["online", "offline"] = "online"
    seed: int = 0
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    online: OnlineConfig = field(default_factory=OnlineConfig)
    offline: OfflineConfig = field(default_factory=OfflineConfig)
    inputs: InputsConfig = field(default_factory=InputsConfig)
    env: TrainEnvConfig = field(default_factory=TrainEnvConfig)
    checkpoint_every: int = 1000
    """Gradient steps between resumable checkpoints (online: checked after each round)."""
    tensorboard: bool = True
    """Also write TensorBoard events when ``tensorboard`` is importable."""
    value_check_every: int = 0
    """Every this many gradient steps, roll the greedy policy (epsilon 0) out from the first
    record of ``value_check_cases`` training cases and log the online Q_tot(s_0, u_0) against
    the discounted return it then earns (``value_check.csv``, :mod:`vdmadrl.marl.value_check`);
    0 (default): never."""
    value_check_cases: int = 8
    """Training cases of the value check: the first ones by case id (a fixed set)."""
    flush_denormal: bool = False
    """Train with the CPU's denormal numbers flushed to zero (``torch.set_flush_denormal``)
    in the training thread. Adam's moment estimates of weights whose gradient stays zero
    decay through the denormal range, where each operation costs ~100 cycles: in the paper
    preset's trained learners 22-37 % of the optimizer state is denormal, and flushing makes
    an update 1.34x (QPLEX) to 1.50x (CW-QMIX) faster (``benchmarks/train_throughput.py
    --denormals``), the parameters after 390 updates equal to the bit there. Values below
    ~1.2e-38 become 0, so a run is not guaranteed to be the run without it. False (the
    default): IEEE arithmetic, as the published numbers; the ``paper`` preset sets it."""
    device: str = "cpu"
    """Where the learner trains: ``"cpu"`` (the default), ``"cuda"`` / ``"cuda:N"`` (an NVIDIA
    GPU) or ``"mps"`` (an Apple GPU). The parameters, optimiser state and minibatches live
    there; the env, the replay buffer and the saved files stay on the CPU. A run on another
    device does not give the CPU's numbers to the bit (its kernels round differently)."""

    def __post_init__(self) -> None:
        if not isinstance(self.device, str) or not re.fullmatch(r"cpu|mps|cuda(:\d+)?", self.device):
            raise ValueError(f"device must be 'cpu', 'cuda', 'cuda:N' or 'mps', got {self.device!r}")
        if self.mode not in ("online", "offline"):
            raise ValueError(f"mode must be 'online' or 'offline', got {self.mode!r}")
        if self.checkpoint_every < 1:
            raise ValueError(f"checkpoint_every must be >= 1, got {self.checkpoint_every}")
        if self.value_check_every < 0:
            raise ValueError(f"value_check_every must be >= 0, got {self.value_check_every}")
        if self.value_check_cases < 1:
            raise ValueError(f"value_check_cases must be >= 1, got {self.value_check_cases}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        within("seed", self.seed, 0, MAX_SEED)
        for name in ("checkpoint_every", "value_check_every"):
            within(name, getattr(self, name), 0 if name == "value_check_every" else 1,
                   MAX_UPDATES)
        within("value_check_cases", self.value_check_cases, 1, 100_000)


def config_to_dict(config: Any) -> dict[str, Any]:
    """A JSON-ready dict of a (nested) config dataclass; tuples become lists."""
    return dataclasses.asdict(config)


def _coerce(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ValueError(f"{where}: expected a mapping, got {type(value).__name__}")
        return config_from_dict(tp, value, _where=where)
    if origin in (typing.Union, types.UnionType):
        if value is None:
            return None
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _coerce(args[0], value, where) if len(args) == 1 else value
    if origin is tuple and isinstance(value, list | tuple):
        return tuple(value)
    return value


def config_from_dict(cls: type, data: dict[str, Any], *, _where: str = "") -> Any:
    """Build config dataclass ``cls`` from a (JSON) dict; unknown keys raise ValueError."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    prefix = f"{_where}." if _where else ""
    if unknown:
        raise ValueError(f"unknown config key(s) for {cls.__name__}: {[prefix + k for k in unknown]}")
    kwargs = {k: _coerce(hints[k], v, prefix + k) for k, v in data.items()}
    return cls(**kwargs)
