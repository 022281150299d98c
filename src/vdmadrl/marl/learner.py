"""One Learner for every mixer: agents + mixer + target networks + optimiser.

``Learner.update(batch)`` holds the only TD logic of the package (online and offline
training both call it). The mixer class comes from the registry and its capability flags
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
  the levels with ``pi_b(u|s) / max_u pi_b(u|s) >= tau`` (:meth:`Learner.support`). The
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

from vdmadrl.io import damaged, load_torch, save_torch
from vdmadrl.marl import losses
from vdmadrl.marl.buffer import TransitionBatch
from vdmadrl.marl.config import LearnerConfig, config_from_dict, config_to_dict
from vdmadrl.marl.mixers import make_mixer, mixer_class
from vdmadrl.marl.networks import AgentQNetworks

__all__ = ["Learner"]

_FORMAT = 1


class Learner:
    """Agents, mixer and their targets, trained by :meth:`update`.

    Args:
        n_agents: N (2: propofol, remifentanil).
        n_actions: K action levels per agent (the largest if they differ; see
            ``config.n_actions_per_agent``).
        state_dim: S.
        config: the learner configuration.
        seed: seeds the parameter initialisation (inside a forked torch RNG, so the global
            torch RNG is left untouched); the update itself uses no randomness.

    Example:
        >>> from vdmadrl.marl.config import LearnerConfig
        >>> lr = Learner(n_agents=2, n_actions=3, state_dim=4, config=LearnerConfig(mixer="vdn"))
        >>> lr.greedy_actions(torch.zeros(1, 4), torch.full((1, 2), -1)).shape
        torch.Size([1, 2])
    """

    def __init__(self, *, n_agents: int, n_actions: int, state_dim: int,
                 config: LearnerConfig, seed: int = 0):
        if config.agent != "mlp":
            raise ValueError(f"Learner holds feed-forward agents; agent={config.agent!r} needs "
                             "vdmadrl.marl.recurrent.make_learner")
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
            self.agents = AgentQNetworks(n_agents, state_dim, n_actions,
                                         hidden=config.agent_hidden,
                                         share_params=config.share_agent_params)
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

    # ------------------------------------------------------------------ acting
    def _masked(self, q: torch.Tensor, allowed: torch.Tensor | None = None) -> torch.Tensor:
        """``q (B, N, K)`` with unavailable (padded) levels, and those outside ``allowed
        (B, N, K)`` when given, at -inf, for max/argmax."""
        keep = self.avail_actions if allowed is None else self.avail_actions & allowed
        return q.masked_fill(~keep, float("-inf"))

    def behaviour_logits(self, state: torch.Tensor, last_actions: torch.Tensor) -> torch.Tensor:
        """Behaviour model's logits ``(B, S), (B, N) -> (B, N, K)``, padded levels at -inf
        (``log_softmax`` of them is ``log pi_b(u_i | s)``)."""
        if self.behaviour is None:
            raise ValueError("this learner has no behaviour model (LearnerConfig.bcq_threshold is None)")
        return self._masked(self.behaviour(state, last_actions))

    @torch.no_grad()
    def support(self, state: torch.Tensor, last_actions: torch.Tensor) -> torch.Tensor | None:
        """BCQ's allowed levels ``(B, N, K)`` bool: ``pi_b(u|s) / max_u pi_b(u|s) >= tau``,
        computed as ``logit_u - max_u logit_u >= log tau`` (the softmax normaliser cancels;
        tau = 0 allows every available level). Each agent's most likely level is always
        allowed; padded levels never are. None when BCQ is off."""
        tau = self.config.bcq_threshold
        if tau is None:
            return None
        logits = self.behaviour_logits(state, last_actions)
        log_tau = math.log(tau) if tau > 0 else float("-inf")
        return ((logits - logits.max(dim=-1, keepdim=True).values) >= log_tau) & self.avail_actions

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
        joint = self.joint_actions()
        b, j = q.shape[0], joint.shape[0]
        idx = joint.unsqueeze(0).expand(b, j, self.n_agents)
        chosen = q.gather(2, idx.transpose(1, 2)).transpose(1, 2)  # (B, J, N)
        s_rep = state.unsqueeze(1).expand(b, j, self.state_dim).reshape(b * j, self.state_dim)
        mixer = self.target_mixer if target else self.mixer
        if central:
            return mixer.central_mix(chosen.reshape(b * j, self.n_agents), s_rep).view(b, j)
        max_q = self._masked(q).max(dim=-1).values.detach()
        max_rep = max_q.unsqueeze(1).expand(b, j, self.n_agents).reshape(b * j, self.n_agents)
        out = mixer(chosen.reshape(b * j, self.n_agents), s_rep,
                    actions=idx.reshape(b * j, self.n_agents), max_agent_qs=max_rep)
        return out.view(b, j)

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
        cfg, cls = self.config, self.mixer_cls
        s, a, la, s2, mask = batch.state, batch.actions, batch.last_actions, batch.next_state, batch.mask

        q = self.agents(s, la)                                       # (B, N, K)
        chosen = q.gather(2, a.unsqueeze(2)).squeeze(2)              # (B, N)
        max_now, greedy_now = self._masked(q.detach()).max(dim=-1)   # (B, N)

        with torch.no_grad():
            q2_target = self.target_agents(s2, a)                    # agents' input at t+1: u_t
            q2_select = self.agents(s2, a) if cfg.double_q else q2_target
            allowed_next = self.support(s2, a)                       # None without BCQ
            greedy_next = self._masked(q2_select, allowed_next).argmax(dim=-1)
            if cls.has_central_q:
                next_value = self.target_mixer.central_q(s2, a, greedy_next)
            else:
                chosen2 = q2_target.gather(2, greedy_next.unsqueeze(2)).squeeze(2)
                max2 = self._masked(q2_target).max(dim=-1).values
                next_value = self.target_mixer(chosen2, s2, actions=greedy_next, max_agent_qs=max2)
            y = losses.td_target(batch.reward, next_value, batch.terminated, cfg.gamma)

        q_tot = self.mixer(chosen, s, actions=a, max_agent_qs=max_now)
        metrics: dict[str, torch.Tensor] = {}
        if cls.has_central_q:
            central_qs = self.mixer.central_agent_qs(s, la)          # (B, N, K)
            q_star = self.mixer.central_mix(central_qs.gather(2, a.unsqueeze(2)).squeeze(2), s)
            with torch.no_grad():
                central_greedy = self.target_mixer.central_q(s, la, greedy_now)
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
                q_jt_greedy = self.mixer(max_now, s, actions=greedy_now)
            l_opt, l_nopt = losses.qtran_penalties(
                sum_max_q=self._masked(q).max(dim=-1).values.sum(dim=1),
                q_jt_greedy=q_jt_greedy, v_jt=self.mixer.state_value(s),
                sum_chosen_q=chosen.sum(dim=1), q_jt_chosen=q_tot, mask=mask)
            loss = loss + cfg.qtran_opt_weight * l_opt + cfg.qtran_nopt_weight * l_nopt
            metrics.update(opt_loss=l_opt, nopt_loss=l_nopt)
        if cfg.cql_alpha > 0:
            valid = self.joint_valid()
            penalty = losses.joint_cql_penalty(self._mix_all(q, s), q_tot, valid=valid, mask=mask)
            if cls.has_central_q:  # Q* provides the bootstrap: keep it conservative too
                penalty = penalty + losses.joint_cql_penalty(
                    self._mix_all(central_qs, s, central=True), q_star, valid=valid, mask=mask)
            loss = loss + cfg.cql_alpha * penalty
            metrics["cql_penalty"] = penalty

        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, cfg.grad_clip_norm)
        self.optimizer.step()
        self.n_updates += 1
        self._update_targets()
        if self.behaviour is not None:
            metrics.update(self._update_behaviour(s, la, a, mask, allowed_next))

        out = {"loss": float(loss.detach()), "td_loss": float(td.detach()),
               "q_tot_mean": float(losses.masked_mean(q_tot.detach(), mask)),
               "target_mean": float(losses.masked_mean(y, mask)),
               "td_abs_mean": float(losses.masked_mean((q_tot.detach() - y).abs(), mask)),
               "grad_norm": float(grad_norm)}
        out.update({k: float(v.detach()) for k, v in metrics.items()})
        return out

    def _update_behaviour(self, s: torch.Tensor, la: torch.Tensor, a: torch.Tensor,
                          mask: torch.Tensor | None,
                          allowed_next: torch.Tensor) -> dict[str, torch.Tensor]:
        """One cross-entropy step of the behaviour model on the recorded actions ``a (B, N)``:
        ``mean_b sum_i -log pi_b(a_i | s)`` (masked mean over samples)."""
        assert self.behaviour is not None and self.behaviour_optimizer is not None
        logp = torch.log_softmax(self.behaviour_logits(s, la), dim=-1)      # (B, N, K)
        nll = -logp.gather(2, a.unsqueeze(2)).squeeze(2).sum(dim=1)         # (B,)
        bc_loss = losses.masked_mean(nll, mask)
        self.behaviour_optimizer.zero_grad(set_to_none=True)
        bc_loss.backward()
        torch.nn.utils.clip_grad_norm_(self.behaviour.parameters(), self.config.grad_clip_norm)
        self.behaviour_optimizer.step()
        frac = allowed_next.sum(dim=(1, 2)).to(s.dtype) / self.avail_actions.sum()
        return {"bcq_loss": bc_loss, "bcq_support": losses.masked_mean(frac, mask)}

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
            **({} if self.behaviour is None else {
                "behaviour": self.behaviour.state_dict(),
                "behaviour_optimizer": self.behaviour_optimizer.state_dict()}),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` output; dims and mixer must match this learner."""
        if state.get("format") != _FORMAT:
            raise ValueError(f"unsupported learner checkpoint format {state.get('format')!r}")
        dims = {"n_agents": self.n_agents, "n_actions": self.n_actions, "state_dim": self.state_dim}
        if state["dims"] != dims:
            raise ValueError(f"checkpoint dims {state['dims']} differ from this learner's {dims}")
        if state["config"]["mixer"] != self.config.mixer:
            raise ValueError(f"checkpoint mixer {state['config']['mixer']!r} differs from "
                             f"{self.config.mixer!r}")
        if (self.behaviour is None) != ("behaviour" not in state):
            raise ValueError("checkpoint and learner differ in having a BCQ behaviour model "
                             "(LearnerConfig.bcq_threshold)")
        self.agents.load_state_dict(state["agents"])
        self.mixer.load_state_dict(state["mixer"])
        self.target_agents.load_state_dict(state["target_agents"])
        self.target_mixer.load_state_dict(state["target_mixer"])
        self.optimizer.load_state_dict(state["optimizer"])
        if self.behaviour is not None:
            self.behaviour.load_state_dict(state["behaviour"])
            self.behaviour_optimizer.load_state_dict(state["behaviour_optimizer"])
        self.n_updates = int(state["n_updates"])

    def save(self, path: str | Path) -> None:
        """``torch.save`` of :meth:`state_dict` (tensors and plain values only), atomically."""
        save_torch(self.state_dict(), path)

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
