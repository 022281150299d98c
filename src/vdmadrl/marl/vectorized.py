"""Several runs of one architecture trained as one stacked model.

The seeds of one mixer x mode x department share every shape: :class:`StackedLearner` holds
their parameters with a leading run dimension ``R`` and takes one gradient step for all of
them at once, ``torch.func.vmap`` over :func:`vdmadrl.marl.learner.td_loss` (the very loss of
:meth:`Learner.update`) with ``torch.func.functional_call``. Each run keeps its own data
stream, replay buffer, exploration and RNG (:func:`train_offline_stacked`,
:func:`train_online_stacked`), so each run's numbers are what the run alone would give, to
float rounding (the batched matrix products and the flat gradient norm round differently).

Per run, exactly as :class:`~vdmadrl.marl.learner.Learner`:

* the parameters of run ``r`` are row ``r`` of one flat ``(R, P)`` tensor (targets likewise);
* the gradient is clipped by **that run's** L2 norm (``clip_grad_norm_`` over its agents and
  mixer);
* Adam / RMSprop are torch's update rules applied row-wise, with each run's own step count
  (so a run that sits a round out, online before its buffer fills, or one resumed at another
  point, keeps its own bias correction);
* hard target copies every ``target_update_interval`` of **its** updates, or Polyak.

With BCQ (``LearnerConfig.bcq_threshold``) the behaviour models are stacked the same way
(``b_flat``, their own clip, row-wise Adam and step counts): each run's support at ``s'``
enters ``td_loss`` as its ``allowed`` mask and filters its greedy actions, as in
:meth:`Learner.update` and :meth:`Learner.greedy_actions`.

Persistence goes through one :class:`Learner` per run (:meth:`StackedLearner.learner`), so
``checkpoint.pt`` and ``model.pt`` of a stacked run are those of a single run and
``Learner.load`` reads them; :func:`run_training_stacked` writes every run's files like
:func:`vdmadrl.marl.train.run_training` and resumes each from its own checkpoint.

Only the feed-forward agents of :mod:`vdmadrl.marl.networks` are stacked.
"""

from __future__ import annotations

import dataclasses
import logging
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.func import functional_call, vmap

from vdmadrl.io import save_torch
from vdmadrl.marl import losses
from vdmadrl.marl.buffer import ReplayBuffer, TransitionBatch, TransitionSet
from vdmadrl.marl.config import (
    LearnerConfig,
    OfflineConfig,
    OnlineConfig,
    TrainConfig,
)
from vdmadrl.marl.learner import Learner, bcq_behaviour_loss, bcq_support, masked_q
from vdmadrl.marl.online import (
    BatchedEnv,
    OnlineGenerators,
    OnlineState,
    check_online_inputs,
    epsilon,
    epsilon_greedy,
)
from vdmadrl.marl.train import (
    CHECKPOINT_FILE,
    EPISODES_FILE,
    METRICS_FILE,
    MODEL_FILE,
    Progress,
    TrainResult,
    _CsvLog,
    _open_run_folder,
    _tensorboard,
    flushed_denormals,
    unresumable,
)

__all__ = [
    "StackedLearner",
    "rollout_round_stacked",
    "run_training_stacked",
    "train_offline_stacked",
    "train_online_stacked",
]

log = logging.getLogger(__name__)

_FIELDS = ("state", "actions", "last_actions", "reward", "next_state", "terminated", "truncated")
_ONLINE, _TARGET = ("agents.", "mixer."), ("target_agents.", "target_mixer.")
_BETAS = (0.9, 0.999)  # torch.optim.Adam's defaults, which Learner uses


class StackedLearner:
    """``R`` learners of one configuration (different seeds) trained by one stacked step.

    Args:
        n_agents, n_actions, state_dim, config: as :class:`Learner` (shared by every run).
        seeds: one parameter-initialisation seed per run (run ``r`` starts exactly as
            ``Learner(..., seed=seeds[r])``).

    Example:
        >>> from vdmadrl.marl.config import LearnerConfig
        >>> st = StackedLearner(n_agents=2, n_actions=3, state_dim=4,
        ...                     config=LearnerConfig(mixer="vdn"), seeds=[0, 1])
        >>> st.greedy_actions(torch.zeros(2, 5, 4), torch.zeros(2, 5, 2, dtype=torch.long)).shape
        torch.Size([2, 5, 2])
    """

    def __init__(self, *, n_agents: int, n_actions: int, state_dim: int, config: LearnerConfig,
                 seeds: Sequence[int]):
        seeds = [int(s) for s in seeds]
        if not seeds:
            raise ValueError("seeds must name at least one run")
        self.n_agents, self.n_actions, self.state_dim = n_agents, n_actions, state_dim
        self.config, self.seeds = config, seeds
        self._learners = [Learner(n_agents=n_agents, n_actions=n_actions, state_dim=state_dim,
                                  config=config, seed=s) for s in seeds]
        t = self._learners[0]
        self.mixer_cls, self.avail_actions = t.mixer_cls, t.avail_actions
        self._nets = t.nets  # the template whose parameters functional_call swaps
        self._joint = t.joint_actions() if config.cql_alpha > 0 else None
        # layout of one run's parameters in a row of the flat tensors (Learner.params order)
        self._online = [p + n for p, mod in zip(_ONLINE, (t.agents, t.mixer), strict=True)
                        for n, _ in mod.named_parameters()]
        self._target = ["target_" + n for n in self._online]
        shapes = dict(t.nets.named_parameters())
        self._shapes = [tuple(shapes[n].shape) for n in self._online]
        sizes = [int(np.prod(s)) for s in self._shapes]
        self._offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        r, p = len(seeds), int(self._offsets[-1])
        with torch.no_grad():
            self.flat = torch.stack([self._row(lr, self._online) for lr in self._learners])
            self.target_flat = torch.stack([self._row(lr, self._target) for lr in self._learners])
        # per-parameter leaves that are views of the flat rows, with their gradients views of
        # one flat gradient: backward accumulates in place, no (R, P) zeros per parameter
        self.flat_grad = torch.zeros(r, p)
        self._leaves = self._views(self.flat, self._online)
        grads = self._views(self.flat_grad, self._online)
        for n, v in self._leaves.items():
            v.requires_grad_(True)
            v.grad = grads[n]
        self._state = {k: torch.zeros(r, p) for k in self._opt_keys()}
        self.opt_steps = np.zeros(r, dtype=np.int64)
        self.n_updates = np.zeros(r, dtype=np.int64)
        self._fns: dict[bool, Callable[..., Any]] = {}
        self._greedy_fn = vmap(self._greedy_one)
        # BCQ: the behaviour models stacked the same way (always Adam, as Learner's), their
        # own step counts; None without BCQ
        self._behaviour = t.behaviour
        if self._behaviour is not None:
            named = list(self._behaviour.named_parameters())
            self._b_names = [n for n, _ in named]
            self._b_shapes = [tuple(v.shape) for _, v in named]
            self._b_offsets = np.concatenate(
                [[0], np.cumsum([int(np.prod(s)) for s in self._b_shapes])]).astype(int)
            with torch.no_grad():
                self.b_flat = torch.stack([self._b_row(lr) for lr in self._learners])
            self.b_flat_grad = torch.zeros_like(self.b_flat)
            self._b_leaves = self._b_views(self.b_flat)
            b_grads = self._b_views(self.b_flat_grad)
            for n, v in self._b_leaves.items():
                v.requires_grad_(True)
                v.grad = b_grads[n]
            self._b_state = {k: torch.zeros_like(self.b_flat) for k in ("exp_avg", "exp_avg_sq")}
            self.b_steps = np.zeros(r, dtype=np.int64)
            self._b_fns: dict[bool, Callable[..., Any]] = {}
            self._support_fn = vmap(self._support_one)

    # ------------------------------------------------------------------ layout
    @property
    def n_runs(self) -> int:
        return len(self.seeds)

    def _opt_keys(self) -> tuple[str, ...]:
        return ("exp_avg", "exp_avg_sq") if self.config.optimizer == "adam" else ("square_avg",)

    @staticmethod
    def _row(learner: Learner, names: list[str]) -> torch.Tensor:
        params = dict(learner.nets.named_parameters())
        return torch.cat([params[n].detach().reshape(-1) for n in names])

    def _views(self, flat: torch.Tensor, names: list[str]) -> dict[str, torch.Tensor]:
        """Name -> ``(R', *shape)`` view of each parameter in ``flat (R', P)``."""
        return _split(flat, names, self._shapes, self._offsets)

    def _b_row(self, learner: Learner) -> torch.Tensor:
        assert learner.behaviour is not None
        return torch.cat([v.detach().reshape(-1) for v in learner.behaviour.parameters()])

    def _b_views(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        """Name -> ``(R', *shape)`` view of each behaviour-model parameter in ``flat (R', Pb)``."""
        return _split(flat, self._b_names, self._b_shapes, self._b_offsets)

    # ------------------------------------------------------------------ acting
    def _greedy_one(self, params: dict[str, torch.Tensor], b_params: dict[str, torch.Tensor],
                    state: torch.Tensor, last_actions: torch.Tensor) -> torch.Tensor:
        q = functional_call(self._nets.agents, params, (state, last_actions), strict=False,
                            tie_weights=False)
        allowed = (self._support_one(b_params, state, last_actions)
                   if self._behaviour is not None else None)
        return masked_q(q, self.avail_actions, allowed).argmax(dim=-1)

    def _behaviour_logits_one(self, b_params: dict[str, torch.Tensor], state: torch.Tensor,
                              last_actions: torch.Tensor) -> torch.Tensor:
        """One run's :meth:`Learner.behaviour_logits` ``(B, N, K)``."""
        assert self._behaviour is not None
        if not self.config.bcq_last_action:  # the state alone, as Learner.behaviour_logits
            last_actions = torch.full_like(last_actions, -1)
        logits = functional_call(self._behaviour, b_params, (state, last_actions), strict=False,
                                 tie_weights=False)
        return masked_q(logits, self.avail_actions)

    def _support_one(self, b_params: dict[str, torch.Tensor], state: torch.Tensor,
                     last_actions: torch.Tensor) -> torch.Tensor:
        """One run's :meth:`Learner.support` ``(B, N, K)`` bool."""
        assert self.config.bcq_threshold is not None
        return bcq_support(self._behaviour_logits_one(b_params, state, last_actions),
                           self.avail_actions, self.config.bcq_threshold)

    @torch.no_grad()
    def greedy_actions(self, state: torch.Tensor, last_actions: torch.Tensor,
                       runs: Sequence[int] | None = None) -> torch.Tensor:
        """Each run's decentralised greedy actions: ``(R', B, S), (R', B, N) -> (R', B, N)``
        for the runs ``runs`` (all when None), in that order."""
        rows = list(range(self.n_runs)) if runs is None else list(runs)
        if state.shape[0] != len(rows) or last_actions.shape[:2] != state.shape[:2]:
            raise ValueError(f"state must be (R'={len(rows)}, B, S) and last_actions "
                             f"(R', B, N), got {tuple(state.shape)} and {tuple(last_actions.shape)}")
        if runs is not None:  # every run's kernels, whoever acts (as in update)
            s_all = state.new_zeros((self.n_runs, *state.shape[1:]))
            la_all = last_actions.new_zeros((self.n_runs, *last_actions.shape[1:]))
            s_all[rows], la_all[rows] = state, last_actions
            return self.greedy_actions(s_all, la_all)[rows]
        agents = {n[len("agents."):]: v for n, v in self._views(self.flat, self._online).items()
                  if n.startswith("agents.")}
        b_params = self._b_views(self.b_flat) if self._behaviour is not None else {}
        return self._greedy_fn(agents, b_params, state, last_actions)

    # ------------------------------------------------------------------ training
    def _loss_fn(self, has_mask: bool) -> Callable[..., Any]:
        if has_mask not in self._fns:
            kwargs = {"config": self.config, "mixer_cls": self.mixer_cls,
                      "avail_actions": self.avail_actions, "joint": self._joint}

            def one_run(params: dict[str, torch.Tensor], *tensors: torch.Tensor) -> Any:
                batch = TransitionBatch(*tensors[:7], mask=tensors[7] if has_mask else None)
                allowed = tensors[-1] if self._behaviour is not None else None
                return functional_call(self._nets, params, (batch,), {**kwargs, "allowed": allowed},
                                       strict=False, tie_weights=False)

            self._fns[has_mask] = vmap(one_run)
        return self._fns[has_mask]

    def update(self, batches: Sequence[TransitionBatch | None]) -> list[dict[str, float] | None]:
        """One gradient step of every run whose batch is not None; the others stand still.

        Args:
            batches: one minibatch per run (all of the same size B), or None to skip a run.
        Returns:
            Per run, :meth:`Learner.update`'s metrics (None for a skipped run).
        """
        if len(batches) != self.n_runs:
            raise ValueError(f"update needs one batch (or None) per run ({self.n_runs}), "
                             f"got {len(batches)}")
        runs = [i for i, b in enumerate(batches) if b is not None]
        if not runs:
            return [None] * self.n_runs
        if len({len(batches[i]) for i in runs}) != 1:  # type: ignore[arg-type]
            raise ValueError("every run's batch must have the same size")
        # a run that sits out computes on a stand-in batch and is not stepped: every run's
        # numbers come from the same R-run kernels whoever takes part (resume is exact)
        full = [b if b is not None else batches[runs[0]] for b in batches]
        has_mask = any(b.mask is not None for b in full)  # type: ignore[union-attr]
        tensors = [torch.stack([getattr(b, f) for b in full]) for f in _FIELDS]
        if has_mask:
            tensors.append(torch.stack([b.mask if b.mask is not None else torch.ones(len(b))
                                        for b in full]))  # type: ignore[union-attr]
        self._learners[0]._check_batch(TransitionBatch(
            *(t.reshape(-1, *t.shape[2:]) for t in tensors[:7])))
        params = {**self._leaves, **self._views(self.target_flat, self._target)}
        allowed = None
        if self._behaviour is not None:  # BCQ's support at s' (before the behaviour step)
            with torch.no_grad():
                allowed = self._support_fn(self._b_views(self.b_flat), tensors[4], tensors[1])
        loss, metrics = self._loss_fn(has_mask)(
            params, *tensors, *(() if allowed is None else (allowed,)))
        self.flat_grad.zero_()
        total = loss.sum() if len(runs) == self.n_runs else (loss * self._on(runs)).sum()
        with warnings.catch_warnings():  # the grads are strided views of flat_grad, by design
            warnings.filterwarnings("ignore", message="grad and param do not obey")
            total.backward()
        grad_norm = self._step(runs, self.flat_grad)
        cols = {"loss": loss.detach(), **{k: metrics.pop(k) for k in
                                          ("td_loss", "q_tot_mean", "target_mean", "td_abs_mean")},
                "grad_norm": grad_norm, **metrics}
        if allowed is not None:
            cols.update(self._update_behaviour(runs, tensors, has_mask, allowed))
        values = {k: v.tolist() for k, v in cols.items()}
        out: list[dict[str, float] | None] = [None] * self.n_runs
        for i in runs:
            out[i] = {k: float(v[i]) for k, v in values.items()}
        return out

    def _update_behaviour(self, runs: list[int], tensors: list[torch.Tensor], has_mask: bool,
                          allowed: torch.Tensor) -> dict[str, torch.Tensor]:
        """:meth:`Learner._update_behaviour` of the runs ``runs``: one cross-entropy step of
        each run's behaviour model, clipped by its own norm, row-wise Adam. Returns every
        run's ``bcq_loss`` and ``bcq_support`` ``(R,)``."""
        if has_mask not in self._b_fns:
            def one_run(b_params: dict[str, torch.Tensor], s: torch.Tensor, la: torch.Tensor,
                        a: torch.Tensor, allowed: torch.Tensor, *mask: torch.Tensor) -> Any:
                m = mask[0] if has_mask else None
                frac = allowed.sum(dim=(1, 2)).to(s.dtype) / self.avail_actions.sum()
                return (bcq_behaviour_loss(self._behaviour_logits_one(b_params, s, la), a, m),
                        losses.masked_mean(frac, m).detach())

            self._b_fns[has_mask] = vmap(one_run)
        mask = tensors[7:8] if has_mask else []
        bc_loss, support = self._b_fns[has_mask](self._b_leaves, tensors[0], tensors[2],
                                                 tensors[1], allowed, *mask)
        self.b_flat_grad.zero_()
        total = bc_loss.sum() if len(runs) == self.n_runs else (bc_loss * self._on(runs)).sum()
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="grad and param do not obey")
            total.backward()
        with torch.no_grad():
            g, _ = _clip_rows(self.b_flat_grad, self._b_offsets, self.config.grad_clip_norm)
            self._step_rows(runs, self.b_steps, self.b_flat, g, self._b_state, "adam")
        return {"bcq_loss": bc_loss.detach(), "bcq_support": support}

    def _on(self, runs: list[int]) -> torch.Tensor:
        on = torch.zeros(self.n_runs)
        on[runs] = 1.0
        return on

    @torch.no_grad()
    def _step(self, runs: list[int], grad: torch.Tensor) -> torch.Tensor:
        """Clip each run's gradient by its own norm, then the optimiser step and the target
        update of the runs ``runs``. ``grad (R, P)``; returns every run's norm before
        clipping ``(R,)``."""
        cfg = self.config
        g, norm = _clip_rows(grad, self._offsets, cfg.grad_clip_norm)
        self._step_rows(runs, self.opt_steps, self.flat, g, self._state, cfg.optimizer)
        self.n_updates[runs] += 1
        if cfg.target_tau is not None:
            tau = cfg.target_tau
            idx = torch.tensor(runs)
            self.target_flat.index_copy_(
                0, idx, self.target_flat[idx].mul_(1.0 - tau).add_(self.flat[idx], alpha=tau))
        else:
            due = [i for i in runs if self.n_updates[i] % cfg.target_update_interval == 0]
            if due:
                d = torch.tensor(due)
                self.target_flat.index_copy_(0, d, self.flat[d])
        return norm

    def _step_rows(self, runs: list[int], steps: np.ndarray, flat: torch.Tensor, g: torch.Tensor,
                   state: dict[str, torch.Tensor], optimizer: str) -> None:
        """The optimiser step of the rows ``runs`` of ``flat (R, P)`` with the clipped
        gradient ``g (R, P)``; ``steps (R,)`` and ``state`` advance in place."""
        steps[runs] += 1
        groups: dict[int, list[int]] = {}
        for i in runs:  # runs at the same step count share torch's scalar arithmetic
            groups.setdefault(int(steps[i]), []).append(i)
        for step, rows in groups.items():
            if len(rows) == self.n_runs:
                self._optimizer_rows(step, flat, g, state, optimizer)
                continue
            idx = torch.tensor(rows)
            p, st = flat[idx], {k: v[idx] for k, v in state.items()}
            self._optimizer_rows(step, p, g[idx], st, optimizer)
            flat.index_copy_(0, idx, p)
            for k, v in st.items():
                state[k].index_copy_(0, idx, v)

    def _optimizer_rows(self, step: int, p: torch.Tensor, g: torch.Tensor,
                        st: dict[str, torch.Tensor], optimizer: str) -> None:
        """torch's Adam / RMSprop (foreach, defaults otherwise) on rows at step ``step``."""
        cfg = self.config
        if optimizer == "adam":
            b1, b2 = _BETAS
            st["exp_avg"].lerp_(g, 1 - b1)
            st["exp_avg_sq"].mul_(b2).addcmul_(g, g, value=1 - b2)
            bc1, bc2 = 1 - b1**step, 1 - b2**step
            denom = st["exp_avg_sq"].sqrt().div_(bc2**0.5).add_(cfg.adam_eps)
            p.addcdiv_(st["exp_avg"], denom, value=-(cfg.lr / bc1))
        else:
            a = cfg.rmsprop_alpha
            st["square_avg"].mul_(a).addcmul_(g, g, value=1 - a)
            p.addcdiv_(g, st["square_avg"].sqrt().add_(cfg.rmsprop_eps), value=-cfg.lr)

    # ------------------------------------------------------------------ persistence
    @torch.no_grad()
    def learner(self, run: int) -> Learner:
        """Run ``run`` as a :class:`Learner` (parameters, targets, optimiser state and
        counter copied out of the stack): save it, evaluate it, or keep training it alone."""
        lr = self._learners[run]
        for names, flat in ((self._online, self.flat), (self._target, self.target_flat)):
            views = self._views(flat[run:run + 1].detach(), names)
            params = dict(lr.nets.named_parameters())
            for n in names:
                params[n].copy_(views[n][0])
        opt = lr.optimizer.state_dict()
        step = int(self.opt_steps[run])
        state: dict[int, dict[str, torch.Tensor]] = {}
        if step > 0:
            moments = {k: self._views(v[run:run + 1], self._online) for k, v in self._state.items()}
            for j, n in enumerate(self._online):
                state[j] = {"step": torch.tensor(float(step)),
                            **{k: m[n][0].clone() for k, m in moments.items()}}
        lr.optimizer.load_state_dict({"state": state, "param_groups": opt["param_groups"]})
        if lr.behaviour is not None:
            assert lr.behaviour_optimizer is not None
            views = self._b_views(self.b_flat[run:run + 1].detach())
            for n, v in lr.behaviour.named_parameters():
                v.copy_(views[n][0])
            b_step, b_state = int(self.b_steps[run]), {}
            if b_step > 0:
                moments = {k: self._b_views(v[run:run + 1]) for k, v in self._b_state.items()}
                for j, n in enumerate(self._b_names):
                    b_state[j] = {"step": torch.tensor(float(b_step)),
                                  **{k: m[n][0].clone() for k, m in moments.items()}}
            lr.behaviour_optimizer.load_state_dict(
                {"state": b_state,
                 "param_groups": lr.behaviour_optimizer.state_dict()["param_groups"]})
        lr.n_updates = int(self.n_updates[run])
        return lr

    @torch.no_grad()
    def load_run(self, run: int, state: dict[str, Any]) -> None:
        """Load a :meth:`Learner.state_dict` (a single run's, or a stacked run's) into row
        ``run``; its dims, mixer and seed must match."""
        if int(state.get("seed", -1)) != self.seeds[run]:
            raise ValueError(f"run {run}: checkpoint seed {state.get('seed')!r} differs from "
                             f"{self.seeds[run]}")
        lr = self._learners[run]
        lr.load_state_dict(state)
        self.flat[run] = self._row(lr, self._online)
        self.target_flat[run] = self._row(lr, self._target)
        opt = lr.optimizer.state_dict()["state"]
        if opt:
            for k in self._opt_keys():
                self._state[k][run] = torch.cat([opt[j][k].reshape(-1)
                                                 for j in range(len(self._online))])
            self.opt_steps[run] = int(opt[0]["step"])
        else:
            for k in self._opt_keys():
                self._state[k][run] = 0.0
            self.opt_steps[run] = 0
        if lr.behaviour is not None:
            assert lr.behaviour_optimizer is not None
            self.b_flat[run] = self._b_row(lr)
            b_opt = lr.behaviour_optimizer.state_dict()["state"]
            for k in self._b_state:
                self._b_state[k][run] = (torch.cat([b_opt[j][k].reshape(-1)
                                                    for j in range(len(self._b_names))])
                                         if b_opt else 0.0)
            self.b_steps[run] = int(b_opt[0]["step"]) if b_opt else 0
        self.n_updates[run] = lr.n_updates


def _split(flat: torch.Tensor, names: list[str], shapes: list[tuple[int, ...]],
           offsets: np.ndarray) -> dict[str, torch.Tensor]:
    """Name -> ``(R', *shape)`` view of each parameter laid out by ``offsets`` in
    ``flat (R', P)``."""
    r, o = flat.shape[0], offsets
    return {n: flat[:, o[i]:o[i + 1]].view(r, *shp)
            for i, (n, shp) in enumerate(zip(names, shapes, strict=True))}


def _clip_rows(grad: torch.Tensor, offsets: np.ndarray, max_norm: float
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """``clip_grad_norm_``'s arithmetic per row of ``grad (R, P)`` (parameters laid out by
    ``offsets``): the norm of the per-parameter norms. Returns the clipped gradient and each
    row's norm before clipping ``(R,)``."""
    o = offsets
    per_param = torch.stack([torch.linalg.vector_norm(grad[:, o[i]:o[i + 1]], dim=1)
                             for i in range(len(o) - 1)], dim=1)
    norm = torch.linalg.vector_norm(per_param, dim=1)
    coef = (max_norm / (norm + 1e-6)).clamp(max=1.0)
    return grad * coef.unsqueeze(1), norm


# ---------------------------------------------------------------------- offline
def train_offline_stacked(transitions: TransitionSet | Sequence[TransitionSet],
                          learner: StackedLearner, config: OfflineConfig, *,
                          rngs: Sequence[np.random.Generator],
                          on_update: Callable[[int, dict[str, float]], None] | None = None,
                          ) -> StackedLearner:
    """:func:`vdmadrl.marl.offline.train_offline` for every run of ``learner`` at once:
    each run draws its minibatches from its own ``rngs[r]`` (and its own transitions when a
    sequence is given) until its ``n_updates`` reaches ``config.n_updates``.

    ``on_update(run, metrics)`` is called after each step of each run (metrics plus
    ``update``).
    """
    r = learner.n_runs
    sets = list(transitions) if isinstance(transitions, Sequence) else [transitions] * r
    if len(sets) != r or len(rngs) != r:
        raise ValueError(f"need one transition set (or one for all) and one rng per run ({r})")
    for ts in sets:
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


# ---------------------------------------------------------------------- online
class _Envs:
    """The runs' envs: one per run, or one env of ``R x B`` slots (run r in slots
    ``r*B:(r+1)*B``)."""

    def __init__(self, env: BatchedEnv | Sequence[BatchedEnv], n_runs: int):
        if isinstance(env, Sequence):
            if len(env) != n_runs:
                raise ValueError(f"need one env per run ({n_runs}), got {len(env)}")
            self.envs, self.joint = list(env), None
            sizes = {e.batch_size for e in self.envs}
            if len(sizes) != 1:
                raise ValueError(f"the runs' envs must have one batch size, got {sorted(sizes)}")
            self.b = sizes.pop()
        else:
            if env.batch_size % n_runs:
                raise ValueError(f"a joint env needs R x B slots: batch_size {env.batch_size} is "
                                 f"not a multiple of {n_runs} runs")
            self.envs, self.joint = [], env
            self.b = env.batch_size // n_runs
        ref = self.joint if self.joint is not None else self.envs[0]
        self.n_agents, self.n_actions, self.state_dim = ref.n_agents, ref.n_actions, ref.state_dim
        for e in self.envs:
            if (e.n_agents, e.n_actions, e.state_dim) != (self.n_agents, self.n_actions,
                                                           self.state_dim):
                raise ValueError("the runs' envs must have the same n_agents, n_actions, state_dim")
        self.n_runs = n_runs

    def reset(self, runs: list[int], case_ids: np.ndarray, seeds: list[int]
              ) -> tuple[np.ndarray, np.ndarray]:
        """``case_ids (R', B)`` of ``runs`` -> state ``(R', B, S)``, last actions ``(R', B, N)``."""
        if self.joint is None:
            out = [self.envs[r].reset(case_ids[j], seed=seeds[j]) for j, r in enumerate(runs)]
            last = [np.array(self.envs[r].last_actions, dtype=np.int64) for r in runs]
            return np.stack(out), np.stack(last)
        ids = np.resize(case_ids.reshape(-1), self.n_runs * self.b).reshape(self.n_runs, self.b)
        ids[runs] = case_ids
        s = self.joint.reset(ids.reshape(-1), seed=seeds if len(seeds) > 1 else seeds[0])
        s = np.asarray(s).reshape(self.n_runs, self.b, -1)
        last = np.array(self.joint.last_actions, dtype=np.int64).reshape(self.n_runs, self.b, -1)
        return s[runs], last[runs]

    def step(self, runs: list[int], actions: np.ndarray, stepping: np.ndarray
             ) -> tuple[np.ndarray, ...]:
        """Step the envs of ``runs`` (only those with ``stepping``; a joint env steps all)."""
        a, b = len(runs), self.b
        nxt = np.zeros((a, b, self.state_dim), np.float32)
        rew = np.zeros((a, b), np.float32)
        term = np.zeros((a, b), bool)
        trunc = np.ones((a, b), bool)
        if self.joint is None:
            for j, r in enumerate(runs):
                if stepping[j]:
                    s2, rw, te, tr, _ = self.envs[r].step(actions[j])
                    nxt[j], rew[j], term[j], trunc[j] = s2, rw, te, tr
            return nxt, rew, term, trunc
        full = np.zeros((self.n_runs, b, self.n_agents), np.int64)
        full[runs] = actions
        s2, rw, te, tr, _ = self.joint.step(full.reshape(-1, self.n_agents))
        shape = (self.n_runs, b)
        return (np.asarray(s2).reshape(*shape, -1)[runs], np.asarray(rw).reshape(shape)[runs],
                np.asarray(te).reshape(shape)[runs], np.asarray(tr).reshape(shape)[runs])


def rollout_round_stacked(envs: _Envs, learner: StackedLearner, runs: list[int],
                          case_ids: np.ndarray, active: np.ndarray, *, config: OnlineConfig,
                          first_episode: np.ndarray, rngs: list[np.random.Generator],
                          env_seeds: list[int], buffers: list[ReplayBuffer]
                          ) -> list[list[dict[str, float]]]:
    """:func:`vdmadrl.marl.online.rollout_round` for the runs ``runs`` at once.

    Args:
        case_ids, active: ``(R', B)`` each run's cases and real (non-padding) slots.
        first_episode: ``(R',)`` global index of each run's slot 0.
        rngs, env_seeds, buffers: each run's exploration generator, env seed, replay buffer.
    Returns:
        Per run, one dict per active slot (``case_id``, ``episode``, ``return``, ``length``).

    A run draws its exploration only while one of its slots is live, as it would alone.
    """
    a, b = case_ids.shape
    n_avail = np.array(learner.config.n_actions_per_agent or [envs.n_actions] * envs.n_agents)
    state, last = envs.reset(runs, case_ids, env_seeds)
    live = np.asarray(active, dtype=bool).copy()
    ret = np.zeros((a, b))
    length = np.zeros((a, b), dtype=np.int64)
    episode_idx = np.asarray(first_episode).reshape(a, 1) + np.arange(b)
    t = 0
    while live.any():
        greedy = learner.greedy_actions(torch.from_numpy(np.asarray(state, np.float32)),
                                        torch.from_numpy(last), runs=runs).numpy()
        stepping = live.any(axis=1)
        actions = greedy.copy()
        for j in np.flatnonzero(stepping):
            if config.epsilon_schedule == "per_step":
                eps = np.full(b, float(epsilon(t, start=config.epsilon_start,
                                               decay=config.epsilon_decay,
                                               minimum=config.epsilon_min)))
            else:
                eps = epsilon(episode_idx[j], start=config.epsilon_start,
                              decay=config.epsilon_decay, minimum=config.epsilon_min)
            actions[j] = epsilon_greedy(greedy[j], eps, n_avail, rngs[j])
        next_state, reward, terminated, truncated = envs.step(runs, actions, stepping)
        for j in np.flatnonzero(stepping):
            lv = live[j]
            buffers[j].add(state=state[j][lv], actions=actions[j][lv], last_actions=last[j][lv],
                           reward=reward[j][lv], next_state=next_state[j][lv],
                           terminated=terminated[j][lv], truncated=truncated[j][lv])
            ret[j][lv] += reward[j][lv]
            length[j][lv] += 1
            live[j] &= ~(terminated[j] | truncated[j])
        state, last = next_state, actions
        t += 1
    return [[{"case_id": int(case_ids[j, i]), "episode": int(episode_idx[j, i]),
              "return": float(ret[j, i]), "length": int(length[j, i])}
             for i in range(b) if active[j, i]] for j in range(a)]


def train_online_stacked(env: BatchedEnv | Sequence[BatchedEnv], learner: StackedLearner,
                         case_ids: np.ndarray, config: OnlineConfig, *,
                         generators: Sequence[OnlineGenerators],
                         buffers: Sequence[ReplayBuffer] | None = None,
                         states: Sequence[OnlineState] | None = None,
                         on_update: Callable[[int, dict[str, float]], None] | None = None,
                         on_round: Callable[[int, OnlineState, list[dict[str, float]]], None]
                         | None = None) -> list[OnlineState]:
    """:func:`vdmadrl.marl.online.train_online` for every run of ``learner`` at once.

    Args:
        env: one env per run (each of B slots), or one env of ``R x B`` slots that steps
            every run's cases together. Exact per-run results with a joint env need an env
            whose transitions ignore the reset seed (the fitted patient model does; the
            toy env's start noise does not): its one ``reset`` gets all runs' seeds.
        learner: the stacked learner (updated in place).
        case_ids: ``(C,)`` training cases, shared by every run (each shuffles its own order).
        generators, buffers, states: per run, as ``train_online``'s (states advance in place).
        on_update: ``on_update(run, metrics)`` after each of that run's gradient steps.
        on_round: ``on_round(run, state, episodes)`` after each of that run's rounds.
    Returns:
        Each run's final counters.

    The runs advance round by round together; a run resumed further along waits until the
    others reach it, and a run whose buffer has not reached ``learning_starts`` sits the
    round's updates out (as it would alone).
    """
    r = learner.n_runs
    envs = _Envs(env, r)
    case_ids = check_online_inputs(envs, learner, case_ids)
    if len(generators) != r:
        raise ValueError(f"need one OnlineGenerators per run ({r})")
    bufs = list(buffers) if buffers is not None else [
        ReplayBuffer(config.buffer_capacity, envs.state_dim, envs.n_agents) for _ in range(r)]
    sts = list(states) if states is not None else [OnlineState() for _ in range(r)]
    b = envs.b
    n_rounds = -(-case_ids.size // b)
    while True:
        for st in sts:  # a round boundary at the end of an epoch, as train_online's loop
            if st.next_round >= n_rounds:
                st.epoch, st.next_round, st.case_order = st.epoch + 1, 0, []
        pending = [i for i in range(r) if sts[i].epoch < config.n_epochs]
        if not pending:
            return sts
        cursor = min((sts[i].epoch, sts[i].next_round) for i in pending)
        runs = [i for i in pending if (sts[i].epoch, sts[i].next_round) == cursor]
        slots, active, n_cases = [], [], []
        for i in runs:
            st = sts[i]
            if not st.case_order:
                order = (generators[i].cases.permutation(case_ids) if config.shuffle_cases
                         else case_ids)
                st.case_order = [int(c) for c in order]
            chunk = np.asarray(st.case_order[st.next_round * b:(st.next_round + 1) * b])
            act = np.zeros(b, dtype=bool)
            act[:chunk.size] = True
            slots.append(np.resize(chunk, b))
            active.append(act)
            n_cases.append(chunk.size)
        seeds = [int(generators[i].env.integers(2**31)) for i in runs]
        episodes = rollout_round_stacked(
            envs, learner, runs, np.stack(slots), np.stack(active), config=config,
            first_episode=np.array([sts[i].episodes for i in runs]),
            rngs=[generators[i].explore for i in runs], env_seeds=seeds,
            buffers=[bufs[i] for i in runs])
        for j, i in enumerate(runs):
            sts[i].episodes += n_cases[j]
            sts[i].env_steps += sum(int(e["length"]) for e in episodes[j])
        n_up = {i: config.updates_per_case * n_cases[j] for j, i in enumerate(runs)
                if len(bufs[i]) >= max(config.learning_starts, 1)}
        for k in range(max(n_up.values(), default=0)):
            batches = [bufs[i].sample(config.batch_size, generators[i].replay)
                       if n_up.get(i, 0) > k else None for i in range(r)]
            for i, m in enumerate(learner.update(batches)):
                if m is not None and on_update is not None:
                    st = sts[i]
                    on_update(i, {"update": int(learner.n_updates[i]), "epoch": st.epoch,
                                  "episodes": st.episodes, "env_steps": st.env_steps, **m})
        for j, i in enumerate(runs):
            sts[i].next_round += 1
            if on_round is not None:
                on_round(i, sts[i], episodes[j])


# ---------------------------------------------------------------------- files and resume
def _check_group(configs: Sequence[TrainConfig]) -> None:
    """The runs of one stacked group differ in their seed only."""
    if not configs:
        raise ValueError("configs must hold at least one run")
    ref = dataclasses.replace(configs[0], seed=0)
    for k, c in enumerate(configs[1:], 1):
        other = dataclasses.replace(c, seed=0)
        if other != ref:
            diff = [f.name for f in dataclasses.fields(TrainConfig)
                    if getattr(other, f.name) != getattr(ref, f.name)]
            raise ValueError(f"configs[{k}] differs from configs[0] in {diff}: a stacked group "
                             f"shares everything but the seed")
    seeds = [c.seed for c in configs]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"the runs' seeds repeat: {seeds}")


class _RunFiles:
    """One run's folder: config check, checkpoint, CSV logs, TensorBoard (as run_training)."""

    def __init__(self, config: TrainConfig, out_dir: str | Path, dims: dict[str, int],
                 resume: bool):
        self.config, self.dims = config, dims
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.ckpt_path = self.out / CHECKPOINT_FILE
        self.checkpoint = _open_run_folder(self.out, config, dims, resume,
                                           (METRICS_FILE, EPISODES_FILE))
        self.generators = OnlineGenerators.from_seed(config.seed)
        self.buffer = ReplayBuffer(config.online.buffer_capacity, dims["state_dim"],
                                   dims["n_agents"])
        self.online_state = OnlineState()

    def restore(self, stacked: StackedLearner, run: int) -> None:
        if self.checkpoint is not None:
            try:
                stacked.load_run(run, self.checkpoint["learner"])
                self.generators.load_state_dict(self.checkpoint["generators"])
                if self.config.mode == "online":
                    self.buffer.load_state_dict(self.checkpoint["buffer"])
                    self.online_state = OnlineState(**self.checkpoint["online_state"])
            except (KeyError, TypeError, ValueError, RuntimeError) as exc:
                raise unresumable(self.ckpt_path, exc) from None
            log.info("resuming %s at update %d", self.out, stacked.n_updates[run])
        n_done = int(stacked.n_updates[run])
        self.metrics = _CsvLog(self.out / METRICS_FILE)
        self.episodes = _CsvLog(self.out / EPISODES_FILE)
        self.metrics.truncate(lambda r: int(r["update"]) <= n_done)
        self.episodes.truncate(lambda r: int(r["episode"]) < self.online_state.episodes)
        self.tb = _tensorboard(self.out, self.config.tensorboard,
                               purge_step=n_done + 1 if self.checkpoint else None)
        self.last_ckpt = n_done

    def save_checkpoint(self, stacked: StackedLearner, run: int) -> None:
        self.metrics.flush()
        self.episodes.flush()
        state = {"dims": self.dims, "learner": stacked.learner(run).state_dict(),
                 "generators": self.generators.state_dict(),
                 "online_state": dataclasses.asdict(self.online_state)}
        if self.config.mode == "online":
            state["buffer"] = self.buffer.state_dict()
        save_torch(state, self.ckpt_path)
        self.last_ckpt = int(stacked.n_updates[run])

    def log_update(self, row: dict[str, Any]) -> None:
        self.metrics.write(row)
        if self.tb is not None:
            for k, v in row.items():
                if k != "update":
                    self.tb.add_scalar(f"train/{k}", v, row["update"])

    def close(self) -> None:
        for h in (getattr(self, "metrics", None), getattr(self, "episodes", None)):
            if h is not None:
                h.close()
        if getattr(self, "tb", None) is not None:
            self.tb.close()


def run_training_stacked(configs: Sequence[TrainConfig], out_dirs: Sequence[str | Path], *,
                         env: BatchedEnv | Sequence[BatchedEnv] | None = None,
                         case_ids: np.ndarray | None = None,
                         transitions: TransitionSet | Sequence[TransitionSet] | None = None,
                         n_actions: int | None = None, resume: bool = False,
                         progress: Progress | None = None) -> list[TrainResult]:
    """:func:`vdmadrl.marl.train.run_training` for runs of one architecture, stacked.

    Every ``out_dirs[r]`` gets what ``run_training(configs[r], out_dirs[r], ...)`` writes
    (``config.json``, ``metrics.csv``, ``episodes.csv`` online, ``checkpoint.pt``,
    ``model.pt``; ``Learner.load`` reads the model), with the same numbers to float rounding,
    and ``resume=True`` continues each run from its own checkpoint.

    Args:
        configs: the runs' configurations; they may differ in ``seed`` only.
        out_dirs: one run folder each.
        env: online: one env per run (B slots each; exact), or one env of ``R x B`` slots
            (faster; see :func:`train_online_stacked` on exactness).
        case_ids: online: ``(C,)`` training cases.
        transitions: offline: the recorded transitions (one set for all runs, or one each).
        n_actions: offline: action levels K.
        resume: continue each run from its ``checkpoint.pt`` (a fresh start where there is none).
        progress: ``progress(done, total, info)`` over all runs (episodes online, gradient
            steps offline); ``info`` has ``run`` and that run's latest row.
    Raises:
        ResumeError, ValueError: as ``run_training``; configs that differ in more than the seed; as many
            out_dirs as configs.
    """
    configs = list(configs)
    _check_group(configs)
    if configs[0].value_check_every > 0:
        raise ValueError("value_check_every: run_training_stacked does not run the value check; "
                         "train those runs one by one (run_training)")
    if len(out_dirs) != len(configs) or len({Path(o).resolve() for o in out_dirs}) != len(configs):
        raise ValueError("out_dirs must give one distinct folder per config")
    cfg0 = configs[0]
    if cfg0.mode == "online":
        if env is None or case_ids is None:
            raise ValueError("online training needs env= and case_ids=")
        ref = env[0] if isinstance(env, Sequence) else env
        dims = {"n_agents": ref.n_agents, "n_actions": ref.n_actions, "state_dim": ref.state_dim}
    else:
        if transitions is None or n_actions is None:
            raise ValueError("offline training needs transitions= and n_actions=")
        ts0 = transitions[0] if isinstance(transitions, Sequence) else transitions
        dims = {"n_agents": ts0.n_agents, "n_actions": int(n_actions),
                "state_dim": ts0.state_dim}
    files = [_RunFiles(c, o, dims, resume) for c, o in zip(configs, out_dirs, strict=True)]
    stacked = StackedLearner(**dims, config=cfg0.learner, seeds=[c.seed for c in configs])
    try:
        for i, f in enumerate(files):
            f.restore(stacked, i)
        if cfg0.mode == "online":
            assert env is not None and case_ids is not None
            total = cfg0.online.n_epochs * int(np.asarray(case_ids).size) * len(files)

            def on_update_online(run: int, row: dict[str, Any]) -> None:
                files[run].log_update(row)

            def on_round(run: int, st: OnlineState, episodes: list[dict[str, float]]) -> None:
                f = files[run]
                f.online_state = st
                for e in episodes:
                    f.episodes.write({"epoch": st.epoch, **e})
                if stacked.n_updates[run] - f.last_ckpt >= cfg0.checkpoint_every:
                    f.save_checkpoint(stacked, run)
                if progress is not None:
                    progress(sum(g.online_state.episodes for g in files), total,
                             {"run": run, "update": int(stacked.n_updates[run]),
                              "env_steps": st.env_steps,
                              "mean_return": float(np.mean([e["return"] for e in episodes]))})

            with flushed_denormals(cfg0.flush_denormal):
                train_online_stacked(env, stacked, np.asarray(case_ids), cfg0.online,
                                     generators=[f.generators for f in files],
                                     buffers=[f.buffer for f in files],
                                     states=[f.online_state for f in files],
                                     on_update=on_update_online, on_round=on_round)
        else:
            assert transitions is not None
            total = cfg0.offline.n_updates * len(files)

            def on_update_offline(run: int, row: dict[str, Any]) -> None:
                f = files[run]
                f.log_update(row)
                if stacked.n_updates[run] % cfg0.checkpoint_every == 0:
                    f.save_checkpoint(stacked, run)
                if progress is not None:
                    progress(int(stacked.n_updates.sum()), total, {"run": run, **row})

            with flushed_denormals(cfg0.flush_denormal):
                train_offline_stacked(transitions, stacked, cfg0.offline,
                                      rngs=[f.generators.replay for f in files],
                                      on_update=on_update_offline)
        results = []
        for i, f in enumerate(files):
            f.save_checkpoint(stacked, i)
            stacked.learner(i).save(f.out / MODEL_FILE)
            results.append(TrainResult(out_dir=f.out, learner=stacked.learner(i),
                                       n_updates=int(stacked.n_updates[i]),
                                       env_steps=f.online_state.env_steps,
                                       episodes=f.online_state.episodes))
    finally:
        for f in files:
            f.close()
    return results
