"""One Learner for every mixer: agents + mixer + target networks, trained by the learner core.

:func:`td_loss` holds the only TD logic of the package: a pure function of the networks'
parameters and a batch, which the learner core (:mod:`vdmadrl.marl.core`) calls for one run
(``Learner.update(batch)``, online and offline training) or ``torch.func.vmap``-s over the
rows of several runs (the seeds of a stacked training). The mixer class comes from the registry and its capability flags
select the loss terms; nothing here branches on a mixer's name:

* every mixer: ``td_loss(Q_tot(s, u), y)`` with the double-Q target
  ``y = r + gamma (1 - terminated) Q_tot_target(s', u')``, ``u'`` = argmax of the **online**
  agents at ``s'``, values from the target agents, mixed by the target mixer **at s'**;
* ``has_central_q`` (CW/OW-QMIX): y comes from the target central Q* at QMIX's greedy
  ``u'``; the QMIX loss is weighted by ``mixer.weighting`` (weights detached), Q* is
  regressed on the same y;
* ``has_state_value`` (QTRAN): the output is Q_jt; add ``L_opt`` and ``L_nopt`` (Q_jt detached
  inside), which are the only terms that train the agents and V_jt;
* ``cql_alpha > 0``: add the joint CQL penalty over all ``K**N`` joint actions (and on Q* when
  the mixer has one);
* ``bcq_threshold`` set (discrete BCQ, Fujimoto et al. 2019): a behaviour model per agent
  (:class:`~vdmadrl.marl.networks.AgentQNetworks` with logits for outputs) learns the recorded
  actions by cross-entropy, with its own optimiser and clip so the Q update is untouched; the
  argmax that picks ``u'`` in the target, and :meth:`Learner.greedy_actions`, only range over
  the levels with ``pi_b(u|s) / max_u pi_b(u|s) >= tau`` (:meth:`Learner.support`, which
  :func:`td_loss` takes as its ``allowed`` mask; the behaviour model's own step is in the
  core's step (:meth:`vdmadrl.marl.core.LearnerCore.update`), after the Q step, on the
  support it computed before it). The
  per-agent maxima that define Q_tot (QPLEX's ``max_agent_qs``) and the mixers' own greedy
  actions at ``s`` (WQMIX's weights, QTRAN's ``L_opt``) stay unfiltered: they are part of
  the mixer's definition of Q_tot, not of the policy.

Then (in the core) Adam (or RMSprop), grad-norm clip over all trained parameters, and a hard
target copy every ``target_update_interval`` gradient steps or Polyak averaging with
``target_tau``.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import torch
from torch import nn

from vdmadrl.io import damaged, load_torch, save_torch
from vdmadrl.marl import losses
from vdmadrl.marl.buffer import TransitionBatch
from vdmadrl.marl.config import LearnerConfig, config_from_dict
from vdmadrl.marl.core import FORMAT, LearnerCore
from vdmadrl.marl.losses import bcq_behaviour_loss, bcq_support, masked_q
from vdmadrl.marl.mixers import Mixer, make_mixer, mixer_class
from vdmadrl.marl.networks import AgentQNetworks

__all__ = ["Learner", "LearnerNets", "bcq_behaviour_loss", "bcq_support", "masked_q", "mix_all",
           "one_hot", "td_loss"]

_FORMAT = FORMAT


def one_hot(actions: torch.Tensor, n_actions: int) -> torch.Tensor:
    """``(..., N)`` int64 indices in ``[0, K)`` -> ``(..., N, K)`` float32 one-hot.

    Built by comparison rather than ``F.one_hot`` (which checks the index range with a
    data-dependent ``.item()``), so it also runs under ``torch.func.vmap``; the values are
    the same 0.0/1.0.
    """
    return (actions.unsqueeze(-1) == torch.arange(n_actions, device=actions.device)).to(torch.float32)


def mix_all(mixer: Mixer, q: torch.Tensor, state: torch.Tensor, *, joint: torch.Tensor,
            avail_actions: torch.Tensor, central: bool = False) -> torch.Tensor:
    """Mix every joint action ``joint (J, N)``: ``q (B, N, K), state (B, S) -> (B, J)``."""
    b, n, k = q.shape
    j, s = joint.shape[0], state.shape[1]
    idx = joint.unsqueeze(0).expand(b, j, n)
    chosen = q.gather(2, idx.transpose(1, 2)).transpose(1, 2)  # (B, J, N)
    s_rep = state.unsqueeze(1).expand(b, j, s).reshape(b * j, s)
    if central:
        return mixer.central_mix(chosen.reshape(b * j, n), s_rep).view(b, j)
    max_q = masked_q(q, avail_actions).max(dim=-1).values.detach()
    max_rep = max_q.unsqueeze(1).expand(b, j, n).reshape(b * j, n)
    out = mixer(chosen.reshape(b * j, n), s_rep, actions=one_hot(idx.reshape(b * j, n), k),
                max_agent_qs=max_rep)
    return out.view(b, j)


class LearnerNets(nn.Module):
    """The four networks of a learner in one module (so ``torch.func`` can swap their
    parameters for the rows of the learner core; see :mod:`vdmadrl.marl.core`).

    ``forward(batch, **kw)`` is ``loss(self, batch, **kw)``: the learner class's pure loss
    (:func:`td_loss` for feed-forward agents).
    """

    def __init__(self, agents: nn.Module, mixer: Mixer, target_agents: nn.Module,
                 target_mixer: Mixer, *, loss: Any = None):
        super().__init__()
        self.agents, self.mixer = agents, mixer
        self.target_agents, self.target_mixer = target_agents, target_mixer
        self.loss = td_loss if loss is None else loss

    def forward(self, batch: Any, **kwargs: Any) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        return self.loss(self, batch, **kwargs)


def td_loss(nets: LearnerNets, batch: TransitionBatch, *, config: LearnerConfig,
            mixer_cls: type[Mixer], avail_actions: torch.Tensor,
            allowed: torch.Tensor | None = None, joint: torch.Tensor | None = None
            ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The loss of one gradient step (a pure function of the networks' parameters and the
    batch; the module docstring lists its terms). No ``.item()``, no data-dependent control
    flow: it also runs under ``torch.func.vmap`` over the rows of the learner core.

    The feed-forward agents' values, then :func:`mixing_loss`.

    Args:
        nets: online and target agents and mixer.
        batch: ``B`` transitions (validated by the caller).
        config: the learner configuration.
        mixer_cls: the mixer's class (its capability flags pick the loss terms).
        avail_actions: ``(N, K)`` bool, the available levels of each agent.
        allowed: ``(B, N, K)`` bool, the levels the argmax that picks ``u'`` at ``s'`` may
            choose (BCQ's support, :func:`bcq_support`); None: every available level.
        joint: ``(J, N)`` all joint actions (needed when ``config.cql_alpha > 0``).
    Returns:
        ``(loss, metrics)``: the scalar loss (with its graph) and scalar metric tensors
        (``td_loss``, ``q_tot_mean``, ``target_mean``, ``td_abs_mean`` and the terms of the
        mixer's loss), detached.
    """
    q = nets.agents(batch.state, batch.last_actions)                 # (B, N, K)
    with torch.no_grad():
        q2_target = nets.target_agents(batch.next_state, batch.actions)  # input at t+1: u_t
        q2_select = nets.agents(batch.next_state, batch.actions) if config.double_q else q2_target
    return mixing_loss(nets.mixer, nets.target_mixer, batch, q, q2_target, q2_select,
                       config=config, mixer_cls=mixer_cls, avail_actions=avail_actions,
                       allowed=allowed, joint=joint)


def mixing_loss(mixer: Mixer, target_mixer: Mixer, batch: TransitionBatch, q: torch.Tensor,
                q2_target: torch.Tensor, q2_select: torch.Tensor, *, config: LearnerConfig,
                mixer_cls: type[Mixer], avail_actions: torch.Tensor,
                allowed: torch.Tensor | None = None, joint: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The loss terms of the module docstring given the agents' values, whatever the agents
    (feed-forward, :func:`td_loss`; recurrent, :meth:`vdmadrl.marl.recurrent.RecurrentLearner.loss`,
    on its unrolled steps flattened into ``B`` transitions).

    Args:
        mixer, target_mixer: the online and target mixers.
        batch: ``B`` transitions (``mask`` weights each one; None: all count).
        q: ``(B, N, K)`` the online agents' values at ``s`` (with their graph).
        q2_target, q2_select: ``(B, N, K)`` the target and the online agents' values at
            ``s'`` (no graph); ``u'`` is the argmax of ``q2_select`` (double Q), valued by
            ``q2_target``.
        config, mixer_cls, avail_actions, allowed, joint: as :func:`td_loss`.
    Returns:
        As :func:`td_loss`.
    """
    cfg, cls = config, mixer_cls
    k = avail_actions.shape[1]
    s, a, la, s2, mask = batch.state, batch.actions, batch.last_actions, batch.next_state, batch.mask
    is_w = batch.weight  # prioritized replay's importance weights (None: uniform replay)
    a_oh = one_hot(a, k)
    chosen = q.gather(2, a.unsqueeze(2)).squeeze(2)              # (B, N)
    max_now, greedy_now = masked_q(q.detach(), avail_actions).max(dim=-1)  # (B, N)

    with torch.no_grad():
        greedy_next = masked_q(q2_select, avail_actions, allowed).argmax(dim=-1)
        if cls.has_central_q:
            next_value = target_mixer.central_q(s2, a, greedy_next)
        else:
            chosen2 = q2_target.gather(2, greedy_next.unsqueeze(2)).squeeze(2)
            max2 = masked_q(q2_target, avail_actions).max(dim=-1).values
            next_value = target_mixer(chosen2, s2, actions=one_hot(greedy_next, k),
                                      max_agent_qs=max2)
        y = losses.td_target(batch.reward, next_value, batch.terminated, cfg.gamma,
                             batch.discount)

    q_tot = mixer(chosen, s, actions=a_oh, max_agent_qs=max_now)
    metrics: dict[str, torch.Tensor] = {}
    if cls.has_central_q:
        central_qs = mixer.central_agent_qs(s, la)               # (B, N, K)
        q_star = mixer.central_mix(central_qs.gather(2, a.unsqueeze(2)).squeeze(2), s)
        with torch.no_grad():  # OW's weights do not read it: one evaluation of Q* fewer
            central_greedy = (target_mixer.central_q(s, la, greedy_now)
                              if cls.weighting_needs_central_greedy else None)
        w = cls.weighting(q_tot, y, is_greedy=(a == greedy_now).all(dim=1),
                          central_target_greedy=central_greedy, alpha=cfg.wqmix_alpha)
        td = losses.td_loss(q_tot, y, weights=w if is_w is None else w * is_w, mask=mask)
        central_loss = losses.td_loss(q_star, y, weights=is_w, mask=mask)
        loss = td + central_loss
        metrics.update(central_loss=central_loss, weight_mean=losses.masked_mean(w, mask))
    else:
        td = losses.td_loss(q_tot, y, weights=is_w, mask=mask)
        loss = td
    if cls.has_state_value:
        with torch.no_grad():
            q_jt_greedy = mixer(max_now, s, actions=one_hot(greedy_now, k))
        l_opt, l_nopt = losses.qtran_penalties(
            sum_max_q=masked_q(q, avail_actions).max(dim=-1).values.sum(dim=1),
            q_jt_greedy=q_jt_greedy, v_jt=mixer.state_value(s),
            sum_chosen_q=chosen.sum(dim=1), q_jt_chosen=q_tot, mask=mask)
        loss = loss + cfg.qtran_opt_weight * l_opt + cfg.qtran_nopt_weight * l_nopt
        metrics.update(opt_loss=l_opt, nopt_loss=l_nopt)
    if cfg.cql_alpha > 0:
        if joint is None:
            raise ValueError("cql_alpha > 0 needs the joint actions (joint=)")
        valid = avail_actions[torch.arange(avail_actions.shape[0]), joint].all(dim=1)
        penalty = losses.joint_cql_penalty(
            mix_all(mixer, q, s, joint=joint, avail_actions=avail_actions), q_tot,
            valid=valid, mask=mask)
        if cls.has_central_q:  # Q* provides the bootstrap: keep it conservative too
            penalty = penalty + losses.joint_cql_penalty(
                mix_all(mixer, central_qs, s, joint=joint, avail_actions=avail_actions,
                        central=True), q_star, valid=valid, mask=mask)
        loss = loss + cfg.cql_alpha * penalty
        metrics["cql_penalty"] = penalty

    q_tot_d = q_tot.detach()
    out = {"td_loss": td.detach(), "q_tot_mean": losses.masked_mean(q_tot_d, mask),
           "target_mean": losses.masked_mean(y, mask),
           "td_abs_mean": losses.masked_mean((q_tot_d - y).abs(), mask)}
    out.update({name: v.detach() for name, v in metrics.items()})
    if is_w is not None:  # the new priorities of the sampled transitions
        out["td_abs"] = (q_tot_d - y).abs()
    return loss, out




class LearnerBase:
    """What every learner holds and does, whatever its agents: the mixer and the targets, the
    available levels, acting, the joint tables and the checkpoint; its training state (the
    optimiser, the step with its clip and target updates, the counter) lives in the learner
    core (:class:`~vdmadrl.marl.core.LearnerCore`), of this run alone unless a stacked
    training adopted it, and its modules are views of that core's row. Subclasses set
    ``agent`` (the ``LearnerConfig.agent`` they hold) and ``loss_fn`` (their pure loss), and
    build their agents in :meth:`_make_agents`.

    Args:
        n_agents: N (2: propofol, remifentanil).
        n_actions: K action levels per agent (the largest if they differ; see
            ``config.n_actions_per_agent``).
        state_dim: S.
        config: the learner configuration.
        seed: seeds the parameter initialisation (inside a forked torch RNG, so the global
            torch RNG is left untouched); the update itself uses no randomness.
    """

    agent: str = ""
    loss_fn: Any = staticmethod(td_loss)
    behaviour: AgentQNetworks | None = None

    def __init__(self, *, n_agents: int, n_actions: int, state_dim: int,
                 config: LearnerConfig, seed: int = 0):
        if config.agent != self.agent:
            raise ValueError(self._wrong_agent(config.agent))
        self.n_agents, self.n_actions, self.state_dim = n_agents, n_actions, state_dim
        self.config = config
        self.seed = seed
        self.mixer_cls = mixer_class(config.mixer)
        avail = torch.ones(n_agents, n_actions, dtype=torch.bool)
        if config.n_actions_per_agent is not None:
            if len(config.n_actions_per_agent) != n_agents or max(config.n_actions_per_agent) > n_actions:
                raise ValueError(f"n_actions_per_agent {config.n_actions_per_agent} must have "
                                 f"{n_agents} entries, each <= n_actions={n_actions}")
            for i, k in enumerate(config.n_actions_per_agent):
                avail[i, k:] = False
        self.avail_actions = avail
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.agents = self._make_agents()
            self.mixer = make_mixer(config.mixer, n_agents=n_agents, state_dim=state_dim,
                                    n_actions=n_actions, **config.mixer_kwargs)
        self.target_agents = copy.deepcopy(self.agents)
        self.target_mixer = copy.deepcopy(self.mixer)
        for p in (*self.target_agents.parameters(), *self.target_mixer.parameters()):
            p.requires_grad_(False)
        self.nets = LearnerNets(self.agents, self.mixer, self.target_agents, self.target_mixer,
                                loss=type(self).loss_fn)
        self._joint: torch.Tensor | None = None
        self._core: LearnerCore | None = None
        self._row = 0

    def _make_agents(self) -> nn.Module:
        raise NotImplementedError

    def _wrong_agent(self, agent: str) -> str:
        return f"{type(self).__name__} needs config.agent={self.agent!r}, got {agent!r}"

    def _masked(self, q: torch.Tensor, allowed: torch.Tensor | None = None) -> torch.Tensor:
        """``q (..., N, K)`` with unavailable (padded) levels, and those outside ``allowed``
        when given, at -inf, for max/argmax."""
        return masked_q(q, self.avail_actions, allowed)

    def _move_to(self, device: torch.device) -> None:
        """The modules and the level tables on ``device`` (the core calls it)."""
        self.nets.to(device)
        if self.behaviour is not None:
            self.behaviour.to(device)
        self.avail_actions = self.avail_actions.to(device)
        if self._joint is not None:
            self._joint = self._joint.to(device)

    # ------------------------------------------------------------------ the core
    @property
    def core(self) -> LearnerCore:
        """The learner core that holds this run's training state (made on first use: a core
        of this run alone)."""
        if self._core is None:
            LearnerCore([self])  # adopts self: sets _core and _row
        assert self._core is not None
        return self._core

    def alone(self) -> LearnerCore:
        """A core of this run alone: :attr:`core` when it holds one run; otherwise this run
        leaves the stacked core that adopted it for a core of its own (its state copied; the
        stacked core no longer trains it)."""
        if self.core.n_runs != 1:
            LearnerCore([self])
        return self.core

    @property
    def params(self) -> list[nn.Parameter]:
        """The trained parameters: the agents', then the mixer's."""
        return [*self.agents.parameters(), *self.mixer.parameters()]

    @property
    def n_updates(self) -> int:
        """Gradient steps taken."""
        return 0 if self._core is None else int(self._core.n_updates[self._row])

    @property
    def device(self) -> torch.device:
        return self.avail_actions.device

    def __deepcopy__(self, memo: dict[int, Any]) -> LearnerBase:
        """An independent learner of the same class, config and seed with this one's state
        (parameters, targets, optimiser state, counter), in a core of its own."""
        new = type(self)(n_agents=self.n_agents, n_actions=self.n_actions,
                         state_dim=self.state_dim, config=self.config, seed=self.seed)
        new.load_state_dict(self.state_dict())
        memo[id(self)] = new
        return new.to(self.device)

    def to(self, device: str | torch.device) -> LearnerBase:
        """Move the learner (its core's rows, optimiser state and its modules) to ``device``."""
        self.core.to(device)
        return self

    # ------------------------------------------------------------------ joint tables
    def joint_actions(self) -> torch.Tensor:
        """All ``K**N`` joint actions ``(J, N)`` (guarded by ``config.max_joint_actions``)."""
        if self._joint is None:
            self._joint = losses.joint_actions(self.n_agents, self.n_actions,
                                               max_joint=self.config.max_joint_actions
                                               ).to(self.device)
        return self._joint

    def joint_valid(self) -> torch.Tensor:
        """``(J,)`` bool: joint actions made of available levels only."""
        joint = self.joint_actions()
        return self.avail_actions[torch.arange(self.n_agents, device=self.device), joint].all(dim=1)

    def _mix_all(self, q: torch.Tensor, state: torch.Tensor, *, target: bool = False,
                 central: bool = False) -> torch.Tensor:
        """Mix every joint action: ``q (B, N, K), state (B, S) -> (B, J)``."""
        return mix_all(self.target_mixer if target else self.mixer, q, state,
                       joint=self.joint_actions(), avail_actions=self.avail_actions,
                       central=central)

    # ------------------------------------------------------------------ training
    def _check_batch(self, batch: Any) -> None:
        raise NotImplementedError

    def update(self, batch: Any) -> dict[str, float]:
        """One gradient step on ``batch`` (the learner core's step of this run); returns
        scalar metrics.

        Metrics: ``loss`` (total), ``td_loss``, ``q_tot_mean``, ``target_mean``,
        ``td_abs_mean``, ``grad_norm`` (before clipping), plus ``central_loss`` and
        ``weight_mean`` (WQMIX), ``opt_loss`` and ``nopt_loss`` (QTRAN), ``cql_penalty``,
        ``bcq_loss`` (the behaviour model's cross-entropy, before its step) and
        ``bcq_support`` (mean fraction of the available levels allowed at ``s'``).
        """
        core = self.core
        batches: list[Any] = [None] * core.n_runs
        batches[self._row] = batch
        out = core.update(batches)[self._row]
        assert out is not None
        return out

    def gradients(self) -> dict[str, torch.Tensor]:
        """The gradient of the last :meth:`update`, clipped, by parameter name
        (:meth:`LearnerCore.gradients <vdmadrl.marl.core.LearnerCore.gradients>`)."""
        return self.core.gradients(self._row)

    def hard_update_targets(self) -> None:
        """Copy the online agents and mixer into the targets."""
        self.core.hard_update_targets([self._row])

    # ------------------------------------------------------------------ persistence
    _checked_config: tuple[str, ...] = ("mixer",)
    """Config fields a checkpoint must share with the learner that loads it."""

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue training (CPU tensors, state dicts and plain
        values; the optimiser's state as ``torch.optim`` lays it out)."""
        return self.core.run_state_dict(self._row)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` output; dims, the ``_checked_config`` fields and the
        presence of a BCQ behaviour model must match this learner."""
        self.core.load_run(self._row, state, check_seed=False)

    def save(self, path: str | Path) -> None:
        """``torch.save`` of :meth:`state_dict` (tensors and plain values only), atomically."""
        save_torch(self.state_dict(), path)


class Learner(LearnerBase):
    """Feed-forward agents, mixer and their targets, trained by :meth:`update` on
    transitions (the constructor's arguments: :class:`LearnerBase`), and with BCQ the
    behaviour model.

    Example:
        >>> from vdmadrl.marl.config import LearnerConfig
        >>> lr = Learner(n_agents=2, n_actions=3, state_dim=4, config=LearnerConfig(mixer="vdn"))
        >>> lr.greedy_actions(torch.zeros(1, 4), torch.full((1, 2), -1)).shape
        torch.Size([1, 2])
    """

    agent = "mlp"

    def __init__(self, *, n_agents: int, n_actions: int, state_dim: int,
                 config: LearnerConfig, seed: int = 0):
        super().__init__(n_agents=n_agents, n_actions=n_actions, state_dim=state_dim,
                         config=config, seed=seed)
        if config.bcq_threshold is not None:  # after the Q nets: their init is unchanged
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed + 1)
                self.behaviour = AgentQNetworks(n_agents, state_dim, n_actions,
                                                hidden=config.bcq_hidden,
                                                share_params=config.share_agent_params)

    def _make_agents(self) -> nn.Module:
        c = self.config
        return AgentQNetworks(self.n_agents, self.state_dim, self.n_actions,
                              hidden=c.agent_hidden, share_params=c.share_agent_params)

    def _wrong_agent(self, agent: str) -> str:
        return (f"Learner holds feed-forward agents; agent={agent!r} needs "
                "vdmadrl.marl.recurrent.make_learner")

    # ------------------------------------------------------------------ acting
    def behaviour_logits(self, state: torch.Tensor, last_actions: torch.Tensor) -> torch.Tensor:
        """Behaviour model's logits ``(B, S), (B, N) -> (B, N, K)``, padded levels at -inf
        (``log_softmax`` of them is ``log pi_b(u_i | s)``); ``last_actions`` are ignored
        (taken as none) unless ``config.bcq_last_action``."""
        if self.behaviour is None:
            raise ValueError("this learner has no behaviour model (LearnerConfig.bcq_threshold is None)")
        if not self.config.bcq_last_action:  # the state alone
            last_actions = torch.full_like(last_actions, -1)
        return self._masked(self.behaviour(state, last_actions))

    @torch.no_grad()
    def support(self, state: torch.Tensor, last_actions: torch.Tensor) -> torch.Tensor | None:
        """BCQ's allowed levels ``(B, N, K)`` bool, :func:`bcq_support` of the behaviour
        model's logits at ``(state, last_actions)``; None when BCQ is off."""
        tau = self.config.bcq_threshold
        if tau is None:
            return None
        return bcq_support(self.behaviour_logits(state, last_actions), self.avail_actions, tau)

    def agent_qs(self, state: torch.Tensor, last_actions: torch.Tensor, *,
                 target: bool = False) -> torch.Tensor:
        """Per-agent Q values ``(B, S), (B, N) -> (B, N, K)`` (online or target agents)."""
        return (self.target_agents if target else self.agents)(state, last_actions)

    @torch.no_grad()
    def greedy_actions(self, state: torch.Tensor, last_actions: torch.Tensor) -> torch.Tensor:
        """Decentralised greedy actions: each agent's argmax over its available levels (and,
        with BCQ, over its supported levels only, :meth:`support`), ``(B, N)``."""
        q = self.agents(state, last_actions)
        return self._masked(q, self.support(state, last_actions)).argmax(dim=-1)

    # ------------------------------------------------------------------ joint tables
    @torch.no_grad()
    def joint_q_values(self, state: torch.Tensor, last_actions: torch.Tensor, *,
                       central: bool = False) -> torch.Tensor:
        """Q_tot (or Q* when ``central``) of every joint action, ``(B, J)``, rows ordered as
        :meth:`joint_actions`; unavailable joint actions are -inf."""
        if central:
            if not self.mixer_cls.has_central_q:
                raise ValueError(f"mixer {self.config.mixer!r} has no central Q*")
            q = self.mixer.central_agent_qs(state, last_actions)
        else:
            q = self.agents(state, last_actions)
        out = self._mix_all(q, state, central=central)
        return out.masked_fill(~self.joint_valid(), float("-inf"))

    # ------------------------------------------------------------------ training
    def _check_batch(self, batch: TransitionBatch) -> None:
        if not isinstance(batch, TransitionBatch):
            raise ValueError(f"a Learner trains on a TransitionBatch, got {type(batch).__name__}")
        if batch.state.shape[1] != self.state_dim or batch.actions.shape[1] != self.n_agents:
            raise ValueError(f"batch has state dim {batch.state.shape[1]} and {batch.actions.shape[1]} "
                             f"agents; learner expects {self.state_dim} and {self.n_agents}")
        a = batch.actions
        if int(a.min()) < 0 or int(a.max()) >= self.n_actions:
            raise ValueError(f"actions must be in [0, {self.n_actions}), got "
                             f"[{int(a.min())}, {int(a.max())}]")
        if not bool(self.avail_actions.gather(1, a.T.to(self.device)).all()):
            raise ValueError("batch contains unavailable (padded) action levels")
        la = batch.last_actions
        if int(la.min()) < -1 or int(la.max()) >= self.n_actions:
            raise ValueError(f"last_actions must be in [-1, {self.n_actions})")

    @classmethod
    def load(cls, path: str | Path) -> Learner:
        """Rebuild a learner from :meth:`save` output (``weights_only=True``: no code runs).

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
            learner = cls(**state["dims"], config=config, seed=int(state["seed"]))
            learner.load_state_dict(state)
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise damaged(path, "vdmadrl model", exc) from None
        return learner
