"""One Learner for every mixer: agents + mixer + target networks + optimiser.

:func:`td_loss` holds the only TD logic of the package: a pure function of the networks'
parameters and a batch, which ``Learner.update(batch)`` (online and offline training) and the
stacked learner of :mod:`vdmadrl.marl.vectorized` (``torch.func.vmap`` over several runs'
parameters) both call. The mixer class comes from the registry and its capability flags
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
  :func:`td_loss` takes as its ``allowed`` mask; the behaviour model's own step is in
  :meth:`Learner.update`, after the Q step, on the support it computed before it). The
  per-agent maxima that define Q_tot (QPLEX's ``max_agent_qs``) and the mixers' own greedy
  actions at ``s`` (WQMIX's weights, QTRAN's ``L_opt``) stay unfiltered: they are part of
  the mixer's definition of Q_tot, not of the policy.

Then Adam (or RMSprop), grad-norm clip over all trained parameters, and a hard target copy
every ``target_update_interval`` gradient steps or Polyak averaging with ``target_tau``.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import torch
from torch import nn

from vdmadrl.io import damaged, load_torch, save_torch
from vdmadrl.marl import losses
from vdmadrl.marl.buffer import TransitionBatch
from vdmadrl.marl.config import LearnerConfig, config_from_dict, config_to_dict
from vdmadrl.marl.mixers import Mixer, make_mixer, mixer_class
from vdmadrl.marl.networks import AgentQNetworks

__all__ = ["Learner", "LearnerNets", "bcq_behaviour_loss", "bcq_support", "masked_q", "mix_all",
           "one_hot", "td_loss"]

_FORMAT = 1


def masked_q(q: torch.Tensor, avail_actions: torch.Tensor,
             allowed: torch.Tensor | None = None) -> torch.Tensor:
    """``q (B, N, K)`` with unavailable (padded) levels ``avail_actions (N, K)``, and those
    outside ``allowed (B, N, K)`` bool when given, at -inf (for max/argmax)."""
    keep = avail_actions if allowed is None else avail_actions & allowed
    return q.masked_fill(~keep, float("-inf"))


def bcq_support(logits: torch.Tensor, avail_actions: torch.Tensor, threshold: float) -> torch.Tensor:
    """Discrete BCQ's allowed levels ``(B, N, K)`` bool from the behaviour model's logits
    ``(B, N, K)`` (padded levels at -inf): ``pi_b(u|s) / max_u pi_b(u|s) >= tau``, computed
    as ``logit_u - max_u logit_u >= log tau`` (the softmax normaliser cancels; tau = 0 allows
    every available level). Each agent's most likely level is always allowed; padded levels
    ``~avail_actions (N, K)`` never are."""
    log_tau = math.log(threshold) if threshold > 0 else float("-inf")
    return ((logits - logits.max(dim=-1, keepdim=True).values) >= log_tau) & avail_actions


def bcq_behaviour_loss(logits: torch.Tensor, actions: torch.Tensor,
                       mask: torch.Tensor | None = None) -> torch.Tensor:
    """The behaviour model's cross-entropy on the recorded actions: logits ``(B, N, K)``
    (padded levels at -inf), ``actions (B, N)`` -> ``mean_b sum_i -log pi_b(a_i | s)``
    (masked mean over samples), a scalar."""
    logp = torch.log_softmax(logits, dim=-1)                                # (B, N, K)
    nll = -logp.gather(2, actions.unsqueeze(2)).squeeze(2).sum(dim=1)       # (B,)
    return losses.masked_mean(nll, mask)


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
    parameters for a stacked learner; see :mod:`vdmadrl.marl.vectorized`).

    ``forward(batch, **kw)`` is :func:`td_loss` of these networks.
    """

    def __init__(self, agents: AgentQNetworks, mixer: Mixer, target_agents: AgentQNetworks,
                 target_mixer: Mixer):
        super().__init__()
        self.agents, self.mixer = agents, mixer
        self.target_agents, self.target_mixer = target_agents, target_mixer

    def forward(self, batch: TransitionBatch, **kwargs: Any) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        return td_loss(self, batch, **kwargs)


def td_loss(nets: LearnerNets, batch: TransitionBatch, *, config: LearnerConfig,
            mixer_cls: type[Mixer], avail_actions: torch.Tensor,
            allowed: torch.Tensor | None = None, joint: torch.Tensor | None = None
            ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The loss of one gradient step (a pure function of the networks' parameters and the
    batch; the module docstring lists its terms). No ``.item()``, no data-dependent control
    flow: it also runs under ``torch.func.vmap`` over stacked parameters.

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
        y = losses.td_target(batch.reward, next_value, batch.terminated, cfg.gamma)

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
        td = losses.td_loss(q_tot, y, weights=w, mask=mask)
        central_loss = losses.td_loss(q_star, y, mask=mask)
        loss = td + central_loss
        metrics.update(central_loss=central_loss, weight_mean=losses.masked_mean(w, mask))
    else:
        td = losses.td_loss(q_tot, y, mask=mask)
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
    return loss, out


class LearnerBase:
    """What every learner holds and does, whatever its agents: the mixer and the targets, the
    available levels, the optimiser, the gradient step with its clip and target updates, the
    joint tables and the checkpoint. Subclasses set ``agent`` (the ``LearnerConfig.agent``
    they hold) and build their agents in :meth:`_make_agents`.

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
        self.params = [*self.agents.parameters(), *self.mixer.parameters()]
        if config.optimizer == "adam":
            self.optimizer: torch.optim.Optimizer = torch.optim.Adam(
                self.params, lr=config.lr, eps=config.adam_eps, foreach=True)
        else:
            self.optimizer = torch.optim.RMSprop(self.params, lr=config.lr,
                                                 alpha=config.rmsprop_alpha, eps=config.rmsprop_eps,
                                                 foreach=True)
        self.n_updates = 0
        self._joint: torch.Tensor | None = None

    def _make_agents(self) -> nn.Module:
        raise NotImplementedError

    def _wrong_agent(self, agent: str) -> str:
        return f"{type(self).__name__} needs config.agent={self.agent!r}, got {agent!r}"

    def _masked(self, q: torch.Tensor, allowed: torch.Tensor | None = None) -> torch.Tensor:
        """``q (..., N, K)`` with unavailable (padded) levels, and those outside ``allowed``
        when given, at -inf, for max/argmax."""
        return masked_q(q, self.avail_actions, allowed)

    # ------------------------------------------------------------------ joint tables
    def joint_actions(self) -> torch.Tensor:
        """All ``K**N`` joint actions ``(J, N)`` (guarded by ``config.max_joint_actions``)."""
        if self._joint is None:
            self._joint = losses.joint_actions(self.n_agents, self.n_actions,
                                               max_joint=self.config.max_joint_actions)
        return self._joint

    def joint_valid(self) -> torch.Tensor:
        """``(J,)`` bool: joint actions made of available levels only."""
        joint = self.joint_actions()
        return self.avail_actions[torch.arange(self.n_agents), joint].all(dim=1)

    def _mix_all(self, q: torch.Tensor, state: torch.Tensor, *, target: bool = False,
                 central: bool = False) -> torch.Tensor:
        """Mix every joint action: ``q (B, N, K), state (B, S) -> (B, J)``."""
        return mix_all(self.target_mixer if target else self.mixer, q, state,
                       joint=self.joint_actions(), avail_actions=self.avail_actions,
                       central=central)

    # ------------------------------------------------------------------ training
    def _step(self, loss: torch.Tensor, metrics: dict[str, torch.Tensor]) -> dict[str, float]:
        """The optimiser step on ``loss`` (grad-norm clip), the target update, and the
        metrics as floats: ``loss``, the four TD metrics, ``grad_norm``, then the rest."""
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, self.config.grad_clip_norm)
        self.optimizer.step()
        self.n_updates += 1
        self._update_targets()
        first = ("td_loss", "q_tot_mean", "target_mean", "td_abs_mean")
        out = {"loss": float(loss.detach()), **{k: float(metrics[k]) for k in first},
               "grad_norm": float(grad_norm)}
        out.update({k: float(v.detach()) for k, v in metrics.items() if k not in first})
        return out

    @torch.no_grad()
    def _update_targets(self) -> None:
        tau = self.config.target_tau
        pairs = ((self.agents, self.target_agents), (self.mixer, self.target_mixer))
        if tau is not None:
            for online, target in pairs:
                for p, tp in zip(online.parameters(), target.parameters(), strict=True):
                    tp.mul_(1.0 - tau).add_(p, alpha=tau)
        elif self.n_updates % self.config.target_update_interval == 0:
            self.hard_update_targets()

    @torch.no_grad()
    def hard_update_targets(self) -> None:
        """Copy the online agents and mixer into the targets."""
        self.target_agents.load_state_dict(self.agents.state_dict())
        self.target_mixer.load_state_dict(self.mixer.state_dict())

    # ------------------------------------------------------------------ persistence
    _checked_config: tuple[str, ...] = ("mixer",)
    """Config fields a checkpoint must share with the learner that loads it."""

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue training (tensors, state dicts and plain values)."""
        return {
            "format": _FORMAT,
            "dims": {"n_agents": self.n_agents, "n_actions": self.n_actions,
                     "state_dim": self.state_dim},
            "seed": self.seed,
            "config": config_to_dict(self.config),
            "agents": self.agents.state_dict(),
            "mixer": self.mixer.state_dict(),
            "target_agents": self.target_agents.state_dict(),
            "target_mixer": self.target_mixer.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "n_updates": self.n_updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` output; dims and the ``_checked_config`` fields must
        match this learner."""
        if state.get("format") != _FORMAT:
            raise ValueError(f"unsupported learner checkpoint format {state.get('format')!r}")
        dims = {"n_agents": self.n_agents, "n_actions": self.n_actions, "state_dim": self.state_dim}
        if state["dims"] != dims:
            raise ValueError(f"checkpoint dims {state['dims']} differ from this learner's {dims}")
        for key in self._checked_config:
            saved = state["config"].get(key)
            if saved != getattr(self.config, key):
                raise ValueError(f"checkpoint {key} {saved!r} differs from "
                                 f"{getattr(self.config, key)!r}")
        self.agents.load_state_dict(state["agents"])
        self.mixer.load_state_dict(state["mixer"])
        self.target_agents.load_state_dict(state["target_agents"])
        self.target_mixer.load_state_dict(state["target_mixer"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.n_updates = int(state["n_updates"])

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
        self.nets = LearnerNets(self.agents, self.mixer, self.target_agents, self.target_mixer)
        self.behaviour: AgentQNetworks | None = None
        self.behaviour_optimizer: torch.optim.Optimizer | None = None
        if config.bcq_threshold is not None:  # after the Q nets: their init is unchanged
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed + 1)
                self.behaviour = AgentQNetworks(n_agents, state_dim, n_actions,
                                                hidden=config.bcq_hidden,
                                                share_params=config.share_agent_params)
            self.behaviour_optimizer = torch.optim.Adam(self.behaviour.parameters(), lr=config.lr,
                                                        eps=config.adam_eps, foreach=True)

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
        if batch.state.shape[1] != self.state_dim or batch.actions.shape[1] != self.n_agents:
            raise ValueError(f"batch has state dim {batch.state.shape[1]} and {batch.actions.shape[1]} "
                             f"agents; learner expects {self.state_dim} and {self.n_agents}")
        a = batch.actions
        if int(a.min()) < 0 or int(a.max()) >= self.n_actions:
            raise ValueError(f"actions must be in [0, {self.n_actions}), got "
                             f"[{int(a.min())}, {int(a.max())}]")
        if not bool(self.avail_actions.gather(1, a.T).all()):
            raise ValueError("batch contains unavailable (padded) action levels")
        la = batch.last_actions
        if int(la.min()) < -1 or int(la.max()) >= self.n_actions:
            raise ValueError(f"last_actions must be in [-1, {self.n_actions})")

    def update(self, batch: TransitionBatch) -> dict[str, float]:
        """One gradient step on ``batch``; returns scalar metrics.

        Metrics: ``loss`` (total), ``td_loss``, ``q_tot_mean``, ``target_mean``,
        ``td_abs_mean``, ``grad_norm`` (before clipping), plus ``central_loss`` and
        ``weight_mean`` (WQMIX), ``opt_loss`` and ``nopt_loss`` (QTRAN), ``cql_penalty``,
        ``bcq_loss`` (the behaviour model's cross-entropy, before its step) and
        ``bcq_support`` (mean fraction of the available levels allowed at ``s'``).
        """
        self._check_batch(batch)
        s, a, la, s2, mask = batch.state, batch.actions, batch.last_actions, batch.next_state, batch.mask
        allowed_next = self.support(s2, a)                           # None without BCQ
        loss, metrics = td_loss(self.nets, batch, config=self.config, mixer_cls=self.mixer_cls,
                                avail_actions=self.avail_actions, allowed=allowed_next,
                                joint=self.joint_actions() if self.config.cql_alpha > 0 else None)
        out = self._step(loss, metrics)
        if self.behaviour is not None:
            out.update({k: float(v.detach()) for k, v in
                        self._update_behaviour(s, la, a, mask, allowed_next).items()})
        return out

    def _update_behaviour(self, s: torch.Tensor, la: torch.Tensor, a: torch.Tensor,
                          mask: torch.Tensor | None,
                          allowed_next: torch.Tensor) -> dict[str, torch.Tensor]:
        """One cross-entropy step of the behaviour model on the recorded actions ``a (B, N)``
        (:func:`bcq_behaviour_loss`)."""
        assert self.behaviour is not None and self.behaviour_optimizer is not None
        bc_loss = bcq_behaviour_loss(self.behaviour_logits(s, la), a, mask)
        self.behaviour_optimizer.zero_grad(set_to_none=True)
        bc_loss.backward()
        torch.nn.utils.clip_grad_norm_(self.behaviour.parameters(), self.config.grad_clip_norm)
        self.behaviour_optimizer.step()
        frac = allowed_next.sum(dim=(1, 2)).to(s.dtype) / self.avail_actions.sum()
        return {"bcq_loss": bc_loss, "bcq_support": losses.masked_mean(frac, mask)}

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue training (tensors, state dicts and plain values),
        the behaviour model's too with BCQ."""
        return {**super().state_dict(), **({} if self.behaviour is None else {
            "behaviour": self.behaviour.state_dict(),
            "behaviour_optimizer": self.behaviour_optimizer.state_dict()})}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` output; dims and mixer must match this learner."""
        if (self.behaviour is None) != ("behaviour" not in state):
            raise ValueError("checkpoint and learner differ in having a BCQ behaviour model "
                             "(LearnerConfig.bcq_threshold)")
        super().load_state_dict(state)
        if self.behaviour is not None:
            self.behaviour.load_state_dict(state["behaviour"])
            self.behaviour_optimizer.load_state_dict(state["behaviour_optimizer"])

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
