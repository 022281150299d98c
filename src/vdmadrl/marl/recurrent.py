"""Recurrent (GRU) agents trained on chunks of episodes: ``LearnerConfig.agent = "gru"``.

The agent network is pymarl's default RNN agent (``rnn_agent.py``): ``fc -> ReLU -> GRUCell
-> fc``, one per drug or one shared with a one-hot agent id, whose input at step ``t`` is
what the feed-forward agents see (the encoded state and a one-hot of the agent's own
previous action) and whose hidden state carries the episode so far. It is zero at an
episode's start (pymarl's ``init_hidden``).

:class:`RecurrentLearner` is :class:`~vdmadrl.marl.learner.Learner` for such agents: the same
losses (:mod:`vdmadrl.marl.losses`), the same mixers, unchanged, and the same update, term by
term (double-Q target, WQMIX weighting and Q*, QTRAN penalties, joint CQL, grad clip, target
copies), applied to every trained step of a :class:`~vdmadrl.marl.sequences.SequenceBatch`:

1. unroll the online agents over each chunk from a zero hidden state; after a chunk's
   burn-in the hidden state is detached (R2D2: burn-in only warms it up), so no gradient
   reaches the burn-in steps' inputs;
2. unroll the target agents the same way (no gradient); the agents' values at ``s_{t+1}``
   are one more GRU step from the hidden state after ``t`` on ``(s_{t+1}, u_t)``, so the
   target is exact at the last step of a chunk as well;
3. flatten ``(B, L)`` to ``B L`` rows: the mixers see the global state of each step, as for
   the feed-forward agents, and every mean is a masked mean over the trained steps
   (``SequenceBatch.mask``: inside the episode and after burn-in).

The central Q* of CW/OW-QMIX stays the mixer's own feed-forward head on ``(s_t, u_{t-1})``
(the mixers are unchanged), where the wqmix code gives it a recurrent agent of its own.

Acting: :meth:`RecurrentLearner.greedy_step` carries the hidden state from step to step
(the online rollout and :class:`~vdmadrl.eval.policies.GreedyAgentPolicy`);
:meth:`RecurrentLearner.greedy_actions` without ``hidden`` is the first step of an episode.

Selecting by ``config.agent`` (one place): :func:`learner_class`, :func:`make_learner`,
:func:`make_stacked` (the learner core of several seeds), :func:`load_learner`,
:func:`replay_buffer` and :func:`offline_dataset`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from vdmadrl.io import damaged, load_torch
from vdmadrl.marl.buffer import NStepReplayBuffer, ReplayBuffer, TransitionBatch, TransitionSet
from vdmadrl.marl.config import LearnerConfig, config_from_dict
from vdmadrl.marl.core import LearnerCore
from vdmadrl.marl.learner import Learner, LearnerBase, LearnerNets, mixing_loss
from vdmadrl.marl.networks import GroupedLinear, one_hot_actions
from vdmadrl.marl.sequences import SequenceBatch, SequenceBuffer, SequenceSet
from vdmadrl.registry import Entry, Registry

__all__ = [
    "AGENTS",
    "GroupedGRUCell",
    "RecurrentAgentQNetworks",
    "RecurrentLearner",
    "check_data",
    "learner_class",
    "load_learner",
    "make_learner",
    "make_stacked",
    "offline_dataset",
    "replay_buffer",
    "sequence_td_loss",
]

_FORMAT = 1


class GroupedGRUCell(nn.Module):
    """G independent GRU cells: ``x (G, R, in), h (G, R, H) -> h' (G, R, H)``.

    The equations and the initialisation (uniform in +-1/sqrt(H)) of ``torch.nn.GRUCell``::

        r = sigmoid(W_ir x + b_ir + W_hr h + b_hr)
        z = sigmoid(W_iz x + b_iz + W_hz h + b_hz)
        n = tanh(W_in x + b_in + r * (W_hn h + b_hn))
        h' = (1 - z) * n + z * h
    """

    def __init__(self, n_groups: int, in_features: int, hidden: int):
        super().__init__()
        self.hidden = hidden
        self.ih = GroupedLinear(n_groups, in_features, 3 * hidden)
        self.hh = GroupedLinear(n_groups, hidden, 3 * hidden)
        bound = 1.0 / hidden**0.5
        with torch.no_grad():
            for p in self.parameters():
                p.uniform_(-bound, bound)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        return self.step(self.ih(x), h)

    def step(self, gi: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """One step from the input projection ``gi = self.ih(x)`` (computed for a whole
        sequence at once by :meth:`RecurrentAgentQNetworks.unroll`)."""
        i_r, i_z, i_n = gi.chunk(3, dim=-1)
        h_r, h_z, h_n = self.hh(h).chunk(3, dim=-1)
        r = torch.sigmoid(i_r + h_r)
        z = torch.sigmoid(i_z + h_z)
        n = torch.tanh(i_n + r * h_n)
        return (1.0 - z) * n + z * h


class RecurrentAgentQNetworks(nn.Module):
    """GRU Q networks of all agents: ``(state (B, S), last_actions (B, N), hidden (B, N, H))
    -> (Q (B, N, K), hidden' (B, N, H))``.

    Args:
        n_agents: N.
        state_dim: S.
        n_actions: K.
        hidden: H, the width of the fc layer and of the GRU state (pymarl's ``rnn_hidden_dim``).
        share_params: one shared network with a one-hot agent id (True) or one per agent.

    Example:
        >>> net = RecurrentAgentQNetworks(2, 15, 5, hidden=8)
        >>> q, h = net(torch.zeros(4, 15), torch.full((4, 2), -1), net.initial_hidden(4))
        >>> tuple(q.shape), tuple(h.shape)
        ((4, 2, 5), (4, 2, 8))
    """

    def __init__(self, n_agents: int, state_dim: int, n_actions: int, *, hidden: int = 64,
                 share_params: bool = False):
        super().__init__()
        for name, v in (("n_agents", n_agents), ("state_dim", state_dim), ("n_actions", n_actions),
                        ("hidden", hidden)):
            if v < 1:
                raise ValueError(f"{name} must be >= 1, got {v}")
        self.n_agents, self.state_dim, self.n_actions = n_agents, state_dim, n_actions
        self.hidden, self.share_params = hidden, share_params
        g = 1 if share_params else n_agents
        in_dim = state_dim + n_actions + (n_agents if share_params else 0)
        self.fc1 = GroupedLinear(g, in_dim, hidden)
        self.rnn = GroupedGRUCell(g, hidden, hidden)
        self.fc2 = GroupedLinear(g, hidden, n_actions)
        if share_params:
            self.register_buffer("agent_ids", torch.eye(n_agents), persistent=False)

    def initial_hidden(self, batch_size: int) -> torch.Tensor:
        """The hidden state at an episode's start: zeros ``(B, N, H)``."""
        return torch.zeros(batch_size, self.n_agents, self.hidden)

    # layout: shared -> (1, B N, .) rows agent-minor; separate -> (N, B, .)
    def _groups(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, N, D) -> (G, R, D)``."""
        b = x.shape[0]
        return x.reshape(1, b * self.n_agents, -1) if self.share_params else x.transpose(0, 1)

    def _ungroup(self, x: torch.Tensor, b: int) -> torch.Tensor:
        """``(G, R, D) -> (B, N, D)``."""
        return x.reshape(b, self.n_agents, -1) if self.share_params else x.transpose(0, 1)

    def _inputs(self, state: torch.Tensor, last_actions: torch.Tensor) -> torch.Tensor:
        """``(M, S), (M, N) -> (M, N, in)``: state, own last action (one-hot), agent id."""
        if state.ndim != 2 or state.shape[1] != self.state_dim:
            raise ValueError(f"state must be (B, {self.state_dim}), got {tuple(state.shape)}")
        m = state.shape[0]
        if last_actions.shape != (m, self.n_agents):
            raise ValueError(f"last_actions must be (B, N) = ({m}, {self.n_agents}), got "
                             f"{tuple(last_actions.shape)}")
        parts = [state.unsqueeze(1).expand(m, self.n_agents, self.state_dim),
                 one_hot_actions(last_actions, self.n_actions)]
        if self.share_params:
            parts.append(self.agent_ids.unsqueeze(0).expand(m, -1, -1))
        return torch.cat(parts, dim=-1)

    def _check_hidden(self, hidden: torch.Tensor, b: int) -> None:
        if hidden.shape != (b, self.n_agents, self.hidden):
            raise ValueError(f"hidden must be (B, N, H) = ({b}, {self.n_agents}, {self.hidden}), "
                             f"got {tuple(hidden.shape)}")

    def forward(self, state: torch.Tensor, last_actions: torch.Tensor,
                hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One step: Q values ``(B, N, K)`` and the next hidden state ``(B, N, H)``."""
        x = self._inputs(state, last_actions)
        b = x.shape[0]
        self._check_hidden(hidden, b)
        h = self.rnn(torch.relu(self.fc1(self._groups(x))), self._groups(hidden))
        return self._ungroup(self.fc2(h), b), self._ungroup(h, b)

    def unroll(self, state: torch.Tensor, last_actions: torch.Tensor, *,
               hidden: torch.Tensor | None = None,
               detach_after: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Run the agents over sequences.

        Args:
            state: ``(B, L, S)``.
            last_actions: ``(B, L, N)``.
            hidden: ``(B, N, H)`` state before step 0 (zeros when None).
            detach_after: ``(B,)`` int64, per sequence: detach the hidden state after this
                many steps (the burn-in; 0 = never), so that nothing before it gets a gradient.
        Returns:
            ``q (B, L, N, K)`` and ``hiddens (B, L, N, H)``, the hidden state after each step.
        """
        if state.ndim != 3 or last_actions.ndim != 3 or last_actions.shape[:2] != state.shape[:2]:
            raise ValueError(f"state must be (B, L, S) and last_actions (B, L, N), got "
                             f"{tuple(state.shape)} and {tuple(last_actions.shape)}")
        b, n_steps = state.shape[:2]
        h = self.initial_hidden(b) if hidden is None else hidden
        self._check_hidden(h, b)
        # every step's input projection at once, time-major: (G, L, R, .)
        x = self._inputs(state.transpose(0, 1).reshape(n_steps * b, -1),
                         last_actions.transpose(0, 1).reshape(n_steps * b, self.n_agents))
        gx = self._groups(x)
        gi = self.rnn.ih(torch.relu(self.fc1(gx)))
        g = gi.shape[0]
        gi = gi.reshape(g, n_steps, -1, gi.shape[-1])
        h = self._groups(h)
        rows_per_b = h.shape[1] // b
        out = []
        for t in range(n_steps):
            h = self.rnn.step(gi[:, t], h)
            if detach_after is not None:  # no data-dependent branch: it runs under vmap
                stop = (detach_after == t + 1).repeat_interleave(rows_per_b)
                h = torch.where(stop.view(1, -1, 1), h.detach(), h)
            out.append(h)
        hs = torch.stack(out, dim=1)                                       # (G, L, R, H)
        q = self.fc2(hs.reshape(g, -1, self.hidden)).reshape(g, n_steps, -1, self.n_actions)

        def back(y: torch.Tensor) -> torch.Tensor:   # (G, L, R, D) -> (B, L, N, D)
            if self.share_params:                    # R = B N, agent-minor
                return y.reshape(n_steps, b, self.n_agents, -1).transpose(0, 1)
            return y.permute(2, 1, 0, 3)             # G = N, R = B

        return back(q), back(hs)


def sequence_td_loss(nets: LearnerNets, batch: SequenceBatch, *, config: LearnerConfig,
                     mixer_cls: type, avail_actions: torch.Tensor,
                     allowed: torch.Tensor | None = None, joint: torch.Tensor | None = None
                     ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The loss of one gradient step of recurrent agents on chunks of episodes: the terms of
    :func:`~vdmadrl.marl.learner.td_loss`, each a masked mean over the trained steps (steps
    1-3 of the module docstring). A pure function of the networks' parameters and the batch,
    with no data-dependent control flow, so the learner core also ``vmap``-s it over runs.

    Args:
        nets: online and target GRU agents and mixer.
        batch: ``B`` chunks of ``L`` steps (validated by the caller).
        config, mixer_cls, avail_actions, joint: as ``td_loss``.
        allowed: must be None (BCQ is for feed-forward agents).
    Returns:
        As ``td_loss``.
    """
    if allowed is not None:
        raise ValueError("recurrent agents have no BCQ support mask")
    b, n_steps = batch.state.shape[:2]
    m = b * n_steps

    def flat(t: torch.Tensor) -> torch.Tensor:
        return t.reshape(m, *t.shape[2:])

    q_seq, h_seq = nets.agents.unroll(batch.state, batch.last_actions,
                                      detach_after=batch.burn_in)          # (B, L, N, K/H)
    steps = TransitionBatch(state=flat(batch.state), actions=flat(batch.actions),
                            last_actions=flat(batch.last_actions), reward=flat(batch.reward),
                            next_state=flat(batch.next_state),
                            terminated=flat(batch.terminated), truncated=flat(batch.truncated),
                            mask=flat(batch.mask))
    with torch.no_grad():
        _, h_target = nets.target_agents.unroll(batch.state, batch.last_actions)
        # agents' values at s_{t+1}: one more step on (s_{t+1}, u_t) from the state after t
        q2_target = nets.target_agents(steps.next_state, steps.actions, flat(h_target))[0]
        q2_select = (nets.agents(steps.next_state, steps.actions, flat(h_seq).detach())[0]
                     if config.double_q else q2_target)
    return mixing_loss(nets.mixer, nets.target_mixer, steps, flat(q_seq), q2_target, q2_select,
                       config=config, mixer_cls=mixer_cls, avail_actions=avail_actions,
                       joint=joint)


class RecurrentLearner(LearnerBase):
    """GRU agents, mixer and their targets, trained by :meth:`update` on chunks of episodes.

    Same constructor, attributes and methods as :class:`~vdmadrl.marl.learner.Learner`;
    :meth:`update` takes a :class:`~vdmadrl.marl.sequences.SequenceBatch` (make one from a
    transition batch of one-step episodes with ``SequenceBatch.from_steps``); the acting
    methods take an optional ``hidden (B, N, H)`` (zeros: an episode's first step).

    Example:
        >>> from vdmadrl.marl.config import LearnerConfig
        >>> lr = RecurrentLearner(n_agents=2, n_actions=3, state_dim=4,
        ...                       config=LearnerConfig(mixer="vdn", agent="gru", rnn_hidden=8))
        >>> a, h = lr.greedy_step(torch.zeros(1, 4), torch.full((1, 2), -1), lr.initial_hidden(1))
        >>> tuple(a.shape), tuple(h.shape)
        ((1, 2), (1, 2, 8))
    """

    agent = "gru"
    loss_fn = staticmethod(sequence_td_loss)
    _checked_config = ("mixer", "agent", "rnn_hidden")

    def _make_agents(self) -> nn.Module:
        c = self.config
        return RecurrentAgentQNetworks(self.n_agents, self.state_dim, self.n_actions,
                                       hidden=c.rnn_hidden, share_params=c.share_agent_params)

    # ------------------------------------------------------------------ acting
    def initial_hidden(self, batch_size: int) -> torch.Tensor:
        """Zeros ``(B, N, H)``: the hidden state at an episode's start."""
        return self.agents.initial_hidden(batch_size)

    def _hidden(self, hidden: torch.Tensor | None, b: int) -> torch.Tensor:
        return self.initial_hidden(b) if hidden is None else hidden

    def agent_qs(self, state: torch.Tensor, last_actions: torch.Tensor,
                 hidden: torch.Tensor | None = None, *, target: bool = False) -> torch.Tensor:
        """Per-agent Q values ``(B, N, K)`` at one step from ``hidden`` (zeros if None)."""
        net = self.target_agents if target else self.agents
        return net(state, last_actions, self._hidden(hidden, state.shape[0]))[0]

    @torch.no_grad()
    def greedy_step(self, state: torch.Tensor, last_actions: torch.Tensor,
                    hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Greedy actions ``(B, N)`` at this step and the hidden state for the next one."""
        q, h = self.agents(state, last_actions, hidden)
        return self._masked(q).argmax(dim=-1), h

    @torch.no_grad()
    def greedy_actions(self, state: torch.Tensor, last_actions: torch.Tensor,
                       hidden: torch.Tensor | None = None) -> torch.Tensor:
        """Decentralised greedy actions ``(B, N)`` from ``hidden`` (None: an episode's start)."""
        return self.greedy_step(state, last_actions, self._hidden(hidden, state.shape[0]))[0]

    # ------------------------------------------------------------------ joint tables
    @torch.no_grad()
    def joint_q_values(self, state: torch.Tensor, last_actions: torch.Tensor,
                       hidden: torch.Tensor | None = None, *,
                       central: bool = False) -> torch.Tensor:
        """Q_tot (or Q* when ``central``) of every joint action at one step from ``hidden``,
        ``(B, J)``, rows ordered as :meth:`joint_actions`; unavailable ones are -inf."""
        if central:
            if not self.mixer_cls.has_central_q:
                raise ValueError(f"mixer {self.config.mixer!r} has no central Q*")
            q = self.mixer.central_agent_qs(state, last_actions)
        else:
            q = self.agent_qs(state, last_actions, hidden)
        out = self._mix_all(q, state, central=central)
        return out.masked_fill(~self.joint_valid(), float("-inf"))

    # ------------------------------------------------------------------ training
    def _check_batch(self, batch: SequenceBatch) -> None:
        if not isinstance(batch, SequenceBatch):
            raise ValueError(f"a RecurrentLearner trains on a SequenceBatch, got "
                             f"{type(batch).__name__} (SequenceBatch.from_steps converts "
                             "one-step episodes)")
        if batch.state.shape[2] != self.state_dim or batch.actions.shape[2] != self.n_agents:
            raise ValueError(f"batch has state dim {batch.state.shape[2]} and "
                             f"{batch.actions.shape[2]} agents; learner expects "
                             f"{self.state_dim} and {self.n_agents}")
        a = batch.actions
        if int(a.min()) < 0 or int(a.max()) >= self.n_actions:
            raise ValueError(f"actions must be in [0, {self.n_actions}), got "
                             f"[{int(a.min())}, {int(a.max())}]")
        flat = a.reshape(-1, self.n_agents)
        if not bool(self.avail_actions.gather(1, flat.T).all()):
            raise ValueError("batch contains unavailable (padded) action levels")
        la = batch.last_actions
        if int(la.min()) < -1 or int(la.max()) >= self.n_actions:
            raise ValueError(f"last_actions must be in [-1, {self.n_actions})")

    def loss(self, batch: SequenceBatch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The training loss of ``batch`` (with its graph) and its metric tensors:
        :func:`sequence_td_loss` of this learner's networks."""
        self._check_batch(batch)
        return sequence_td_loss(self.nets, batch, config=self.config, mixer_cls=self.mixer_cls,
                                avail_actions=self.avail_actions,
                                joint=self.joint_actions() if self.config.cql_alpha > 0 else None)

    @classmethod
    def load(cls, path: str | Path) -> RecurrentLearner:
        """Rebuild from :meth:`save` output; use :func:`load_learner` for either kind."""
        learner = load_learner(path)
        if not isinstance(learner, cls):
            raise ValueError(f"{path} holds a {type(learner).__name__}, not a {cls.__name__}")
        return learner


# ---------------------------------------------------------------------- selection by config.agent
AGENTS = Registry("agent", [
    Entry("mlp", "vdmadrl.marl.learner:Learner", "feed-forward"),
    Entry("gru", "vdmadrl.marl.recurrent:RecurrentLearner", "recurrent (GRU)"),
])
"""``LearnerConfig.agent`` -> learner class."""


def learner_class(agent: str) -> type:
    """The learner class of an agent type (``"mlp"``: :class:`Learner`)."""
    return AGENTS.load(agent)


def make_learner(*, n_agents: int, n_actions: int, state_dim: int, config: LearnerConfig,
                 seed: int = 0) -> Learner | RecurrentLearner:
    """The learner that ``config.agent`` names."""
    return learner_class(config.agent)(n_agents=n_agents, n_actions=n_actions,
                                       state_dim=state_dim, config=config, seed=seed)


def make_stacked(*, n_agents: int, n_actions: int, state_dim: int, config: LearnerConfig,
                 seeds: Sequence[int], device: str | torch.device | None = None) -> LearnerCore:
    """The learner core of ``len(seeds)`` fresh learners of ``config.agent``'s kind, run ``r``
    starting exactly as ``make_learner(..., seed=seeds[r])``."""
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must name at least one run")
    return LearnerCore([make_learner(n_agents=n_agents, n_actions=n_actions,
                                        state_dim=state_dim, config=config, seed=s)
                           for s in seeds], device=device)


def load_learner(path: str | Path) -> Learner | RecurrentLearner:
    """Load a saved learner of either kind (:meth:`Learner.load` for ``"mlp"`` models).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: ``path`` is not a vdmadrl model or is damaged (the message names it).
    """
    path = Path(path)
    state = load_torch(path, what="vdmadrl model")
    if not isinstance(state, dict) or state.get("format") != _FORMAT:
        raise damaged(path, "vdmadrl model", "no learner state of format 1 in it")
    try:
        config = config_from_dict(LearnerConfig, state["config"])
        cls = learner_class(config.agent)
        if cls is Learner:
            return Learner.load(path)
        learner = cls(**state["dims"], config=config, seed=int(state["seed"]))
        learner.load_state_dict(state)
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise damaged(path, "vdmadrl model", exc) from None
    return learner


def replay_buffer(config: LearnerConfig, capacity: int, state_dim: int,
                  n_agents: int, online: Any = None) -> ReplayBuffer | SequenceBuffer:
    """The online replay of the agent type: transitions (``"mlp"``; n-step ones with
    ``config.n_step > 1``, by priority with ``online.priority_alpha > 0``, ``online`` an
    :class:`~vdmadrl.marl.config.OnlineConfig`) or episodes (``"gru"``)."""
    alpha = 0.0 if online is None else online.priority_alpha
    if config.agent == "gru":
        if alpha > 0:
            raise ValueError("priority_alpha > 0 (prioritized replay) is not implemented for "
                             "agent='gru'; keep 0 or use agent='mlp'")
        return SequenceBuffer(capacity, state_dim, n_agents,
                              sequence_length=config.sequence_length, burn_in=config.burn_in)
    prio = ({} if alpha == 0 else {"priority_alpha": alpha, "priority_beta": online.priority_beta,
                                   "priority_eps": online.priority_eps})
    if config.n_step > 1:
        return NStepReplayBuffer(capacity, state_dim, n_agents, n=config.n_step,
                                 gamma=config.gamma, **prio)
    return ReplayBuffer(capacity, state_dim, n_agents, **prio)


def offline_dataset(transitions: Any, config: LearnerConfig) -> TransitionSet | SequenceSet:
    """The offline data of the agent type from recorded transitions
    (``vdmadrl.sim.spaces.Transitions``): a :class:`TransitionSet` (``"mlp"``) or a
    :class:`SequenceSet` cut by ``caseid`` and ``step`` (``"gru"``)."""
    if config.agent == "gru":
        return SequenceSet.from_transitions(transitions, sequence_length=config.sequence_length,
                                            burn_in=config.burn_in)
    return TransitionSet.from_transitions(transitions, n_step=config.n_step, gamma=config.gamma)


def check_data(config: LearnerConfig, data: Any) -> None:
    """Raise a clear ValueError where the replay or offline data do not fit the agent type."""
    want = (SequenceSet, SequenceBuffer) if config.agent == "gru" else (TransitionSet, ReplayBuffer)
    if not isinstance(data, want):
        raise ValueError(f"agent={config.agent!r} trains on {' or '.join(w.__name__ for w in want)},"
                         f" got {type(data).__name__} (see vdmadrl.marl.recurrent.offline_dataset)")
    if config.agent == "gru" and (data.sequence_length, data.burn_in) != (
            config.sequence_length, config.burn_in):
        raise ValueError(f"the data are cut into chunks of {data.sequence_length} steps with "
                         f"burn-in {data.burn_in}; the config asks for {config.sequence_length} "
                         f"and {config.burn_in}")

