"""The learner core: ``R >= 1`` runs of one configuration trained by one step.

Every learner trains here. A :class:`~vdmadrl.marl.learner.Learner` (feed-forward agents) or
a :class:`~vdmadrl.marl.recurrent.RecurrentLearner` (GRU agents) is the model of one run;
its training state lives in a :class:`LearnerCore`, a core of one run that the learner
makes for itself (so ``Learner.update(batch)`` is the ``R = 1`` case), or of the ``R`` runs
(the seeds of one mixer x mode x department) that a stacked training adopts. The core holds:

* the parameters of run ``r`` as row ``r`` of one flat ``(R, P)`` tensor (targets likewise);
  each learner's modules are views of its row, so the learner always acts, evaluates and
  saves what the core trained, without copies;
* one gradient step for all runs: the learner class's pure loss (``td_loss`` on
  transitions, ``sequence_td_loss`` on chunks of episodes) of **one** run's parameters,
  ``torch.func.vmap``-ed over the rows for ``R > 1``, called directly for ``R = 1`` (the
  same kernels as a plain module call: one run alone gets the numbers it always got, to the
  bit);
* the gradient clipped by **that run's** L2 norm (``clip_grad_norm_``'s arithmetic over its
  agents and mixer);
* Adam / RMSprop as torch's update rules (foreach, torch's defaults otherwise) applied
  row-wise, with each run's own step count (so a run that sits a round out, online before
  its buffer fills, or one resumed at another point, keeps its own bias correction);
* hard target copies every ``target_update_interval`` of **its** updates, or Polyak;
* with BCQ (``LearnerConfig.bcq_threshold``), the behaviour models stacked the same way
  (their own rows, clip, Adam and step counts): each run's support at ``s'`` enters the loss
  as its ``allowed`` mask and filters its greedy actions.

``R`` runs stacked give each run what it gets alone to float rounding: the batched matrix
products of ``vmap`` round differently from the plain ones (``tests/marl/test_vectorized.py``
states by how much).

The rows live on one device (``device``, CPU by default; ``TrainConfig.device`` picks it for a
run): batches are moved there at each step, and :meth:`LearnerCore.to` moves the rows and
the learners' modules together. :meth:`LearnerCore.run_state_dict` is always on the CPU.
"""

from __future__ import annotations

import copy
import dataclasses
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.func import functional_call, vmap

from vdmadrl.marl import losses
from vdmadrl.marl.config import config_to_dict

__all__ = ["FORMAT", "LearnerCore"]

FORMAT = 1
"""The format of a learner's state dict (``model.pt``, a checkpoint's ``learner``)."""

_ONLINE, _TARGET = ("agents.", "mixer."), ("target_agents.", "target_mixer.")
_BETAS = (0.9, 0.999)  # torch.optim.Adam's defaults
_MODULES = ("agents", "mixer", "target_agents", "target_mixer")


class LearnerCore:
    """The training state of ``R`` learners of one configuration (different seeds), trained
    by one step.

    Args:
        learners: the runs' learners (:class:`~vdmadrl.marl.learner.Learner` or
            :class:`~vdmadrl.marl.recurrent.RecurrentLearner`, all of one class, dims and
            config). The core adopts them: their parameters, targets, optimiser state and
            counters are copied into its rows, and their modules become views of those rows.
            ``vdmadrl.marl.recurrent.make_stacked`` makes ``R`` fresh ones from seeds.
        device: where the rows live (default: where the first learner's parameters are).

    Example:
        >>> from vdmadrl.marl.config import LearnerConfig
        >>> from vdmadrl.marl.recurrent import make_stacked
        >>> st = make_stacked(n_agents=2, n_actions=3, state_dim=4,
        ...                   config=LearnerConfig(mixer="vdn"), seeds=[0, 1])
        >>> st.greedy_actions(torch.zeros(2, 5, 4), torch.zeros(2, 5, 2, dtype=torch.long)).shape
        torch.Size([2, 5, 2])
    """

    def __init__(self, learners: Sequence[Any], *, device: str | torch.device | None = None):
        learners = list(learners)
        if not learners:
            raise ValueError("a LearnerCore needs at least one learner")
        if len({id(lr) for lr in learners}) != len(learners):
            raise ValueError("a learner can hold one row of a core only: the learners repeat")
        t = learners[0]
        for k, lr in enumerate(learners[1:], 1):
            if type(lr) is not type(t) or lr.config != t.config or (
                    lr.n_agents, lr.n_actions, lr.state_dim) != (t.n_agents, t.n_actions, t.state_dim):
                raise ValueError(f"learners[{k}] differs from learners[0] in its class, dims or "
                                 "config: the runs of a stack share everything but the seed")
        self._learners = learners
        self.n_agents, self.n_actions, self.state_dim = t.n_agents, t.n_actions, t.state_dim
        self.config, self.seeds = t.config, [int(lr.seed) for lr in learners]
        self.mixer_cls = t.mixer_cls
        self.recurrent = t.config.agent == "gru"
        self._nets = t.nets  # the template whose parameters functional_call swaps
        # layout of one run's parameters in a row of the flat tensors (Learner.params order)
        self._online = [p + n for p, mod in zip(_ONLINE, (t.agents, t.mixer), strict=True)
                        for n, _ in mod.named_parameters()]
        self._target = ["target_" + n for n in self._online]
        shapes = dict(t.nets.named_parameters())
        self._layout = _Layout([tuple(shapes[n].shape) for n in self._online])
        self._behaviour = t.behaviour
        if self._behaviour is not None:
            named = list(self._behaviour.named_parameters())
            self._b_names = [n for n, _ in named]
            self._b_layout = _Layout([tuple(v.shape) for _, v in named])
        self._fns: dict[Any, Callable[..., Any]] = {}
        self.last_td_abs: torch.Tensor | None = None
        """``(R, B)`` each sampled transition's ``|Q_tot - y|`` in the last :meth:`update`
        when its batches carried importance weights (prioritized replay), else None."""
        self._place(device if device is not None else next(t.nets.parameters()).device,
                    adopt=True)

    def __deepcopy__(self, memo: dict[int, Any]) -> LearnerCore:
        """A core of copies of the learners (each copied with its training state)."""
        new = LearnerCore([copy.deepcopy(lr, memo) for lr in self._learners],
                             device=self.device)
        memo[id(self)] = new
        return new

    # ------------------------------------------------------------------ layout
    @property
    def n_runs(self) -> int:
        return len(self.seeds)

    @property
    def device(self) -> torch.device:
        return self.flat.device

    @property
    def avail_actions(self) -> torch.Tensor:
        """``(N, K)`` bool, the available levels of each agent (on the core's device)."""
        return self._learners[0].avail_actions

    def learner(self, run: int) -> Any:
        """Run ``run``'s learner: its modules are views of the core's row, so it acts and
        saves what the core trained (no copy)."""
        return self._learners[run]

    def _opt_keys(self) -> tuple[str, ...]:
        return ("exp_avg", "exp_avg_sq") if self.config.optimizer == "adam" else ("square_avg",)

    def _row(self, learner: Any, names: list[str]) -> torch.Tensor:
        params = dict(learner.nets.named_parameters())
        return self._layout.row([params[n].detach() for n in names])

    def _views(self, flat: torch.Tensor, names: list[str]) -> dict[str, torch.Tensor]:
        """Name -> ``(R', *shape)`` view of each parameter in ``flat (R', P)``."""
        return self._layout.views(flat, names)

    def _b_views(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        """Name -> ``(R', *shape)`` view of each behaviour-model parameter in ``flat (R', Pb)``."""
        return self._b_layout.views(flat, self._b_names)

    @torch.no_grad()
    def _place(self, device: str | torch.device, *, adopt: bool) -> None:
        """Build the rows on ``device`` from the learners' modules (and, when ``adopt``, take
        over each learner's optimiser state and counters from the core that held it), then
        make the modules views of the rows."""
        device = torch.device(device)
        old = [(lr._core, lr._row) if getattr(lr, "_core", None) is not None else None
               for lr in self._learners] if adopt else [(self, r) for r in range(self.n_runs)]
        for lr in self._learners:
            lr._move_to(device)
        r, p = self.n_runs, self._layout.total
        self.flat = torch.stack([self._row(lr, self._online) for lr in self._learners])
        self.target_flat = torch.stack([self._row(lr, self._target) for lr in self._learners])
        state = {k: torch.zeros(r, p, device=device) for k in self._opt_keys()}
        opt_steps, n_updates = np.zeros(r, dtype=np.int64), np.zeros(r, dtype=np.int64)
        for i, src in enumerate(old):
            if src is not None:
                core, j = src
                for k in state:
                    state[k][i] = core._state[k][j].to(device)
                opt_steps[i], n_updates[i] = core.opt_steps[j], core.n_updates[j]
        self._state, self.opt_steps, self.n_updates = state, opt_steps, n_updates
        # per-parameter leaves that are views of the flat rows, with their gradients views of
        # one flat gradient: backward accumulates in place, no (R, P) zeros per parameter
        self.flat_grad = torch.zeros(r, p, device=device)
        self._leaves = _leaves(self._views(self.flat, self._online),
                               self._views(self.flat_grad, self._online))
        if self._behaviour is not None:
            self.b_flat = torch.stack([self._b_layout.row([v.detach() for v in lr.behaviour.parameters()])
                                       for lr in self._learners])
            b_state = {k: torch.zeros_like(self.b_flat) for k in ("exp_avg", "exp_avg_sq")}
            b_steps = np.zeros(r, dtype=np.int64)
            for i, src in enumerate(old):
                if src is not None:
                    core, j = src
                    for k in b_state:
                        b_state[k][i] = core._b_state[k][j].to(device)
                    b_steps[i] = core.b_steps[j]
            self._b_state, self.b_steps = b_state, b_steps
            self.b_flat_grad = torch.zeros_like(self.b_flat)
            self._b_leaves = _leaves(self._b_views(self.b_flat), self._b_views(self.b_flat_grad))
        # each learner's modules: views of its rows, their .grad views of its gradient row
        # (one run alone trains through its modules: backward accumulates there in place)
        for i, lr in enumerate(self._learners):
            grads = self._views(self.flat_grad[i:i + 1], self._online)
            for n, v in self._views(self.flat[i:i + 1], self._online).items():
                _set_param(lr.nets, n, v[0], grad=grads[n][0])
            for n, v in self._views(self.target_flat[i:i + 1], self._target).items():
                _set_param(lr.nets, n, v[0], grad=None)
            if self._behaviour is not None:
                b_grads = self._b_views(self.b_flat_grad[i:i + 1])
                for n, v in self._b_views(self.b_flat[i:i + 1]).items():
                    _set_param(lr.behaviour, n, v[0], grad=b_grads[n][0])
            lr._core, lr._row = self, i

    def to(self, device: str | torch.device) -> LearnerCore:
        """Move the rows, the optimiser state and the learners' modules to ``device``."""
        if torch.device(device) != self.device:
            self._place(device, adopt=False)
            self._fns.clear()
        return self

    # ------------------------------------------------------------------ acting
    def _agents_params(self) -> dict[str, torch.Tensor]:
        return {n[len("agents."):]: v for n, v in self._views(self.flat, self._online).items()
                if n.startswith("agents.")}

    def _greedy_one(self, params: dict[str, torch.Tensor], b_params: dict[str, torch.Tensor],
                    state: torch.Tensor, last_actions: torch.Tensor) -> torch.Tensor:
        q = functional_call(self._nets.agents, params, (state, last_actions), strict=False,
                            tie_weights=False)
        allowed = (self._support_one(b_params, state, last_actions)
                   if self._behaviour is not None else None)
        return losses.masked_q(q, self.avail_actions, allowed).argmax(dim=-1)

    def _greedy_step_one(self, params: dict[str, torch.Tensor], state: torch.Tensor,
                         last_actions: torch.Tensor, hidden: torch.Tensor
                         ) -> tuple[torch.Tensor, torch.Tensor]:
        q, h = functional_call(self._nets.agents, params, (state, last_actions, hidden),
                               strict=False, tie_weights=False)
        return losses.masked_q(q, self.avail_actions).argmax(dim=-1), h

    def _behaviour_logits_one(self, b_params: dict[str, torch.Tensor], state: torch.Tensor,
                              last_actions: torch.Tensor) -> torch.Tensor:
        """One run's :meth:`Learner.behaviour_logits` ``(B, N, K)``."""
        assert self._behaviour is not None
        if not self.config.bcq_last_action:  # the state alone, as Learner.behaviour_logits
            last_actions = torch.full_like(last_actions, -1)
        logits = functional_call(self._behaviour, b_params, (state, last_actions), strict=False,
                                 tie_weights=False)
        return losses.masked_q(logits, self.avail_actions)

    def _support_one(self, b_params: dict[str, torch.Tensor], state: torch.Tensor,
                     last_actions: torch.Tensor) -> torch.Tensor:
        """One run's :meth:`Learner.support` ``(B, N, K)`` bool."""
        assert self.config.bcq_threshold is not None
        return losses.bcq_support(self._behaviour_logits_one(b_params, state, last_actions),
                                  self.avail_actions, self.config.bcq_threshold)

    def _all_runs(self, runs: Sequence[int] | None, *tensors: torch.Tensor
                  ) -> tuple[list[int], list[torch.Tensor]]:
        """The rows ``runs`` (all when None) and ``tensors (R', ...)`` on the device, padded
        with zeros to every run when ``runs`` names a subset (every run's kernels, whoever
        acts, as in :meth:`update`)."""
        rows = list(range(self.n_runs)) if runs is None else list(runs)
        out = []
        for t in tensors:
            if t.shape[0] != len(rows):
                raise ValueError(f"inputs must have one row per acting run ({len(rows)}), got "
                                 f"{tuple(t.shape)}")
            t = t.to(self.device)
            if len(rows) != self.n_runs:
                full = t.new_zeros((self.n_runs, *t.shape[1:]))
                full[rows] = t
                t = full
            out.append(t)
        return rows, out

    @torch.no_grad()
    def greedy_actions(self, state: torch.Tensor, last_actions: torch.Tensor,
                       runs: Sequence[int] | None = None) -> torch.Tensor:
        """Each run's decentralised greedy actions: ``(R', B, S), (R', B, N) -> (R', B, N)``
        for the runs ``runs`` (all when None), in that order (on the CPU). Recurrent agents:
        an episode's first step (:meth:`greedy_step` carries the hidden state)."""
        if state.ndim != 3 or last_actions.shape[:2] != state.shape[:2]:
            raise ValueError(f"state must be (R', B, S) and last_actions (R', B, N), got "
                             f"{tuple(state.shape)} and {tuple(last_actions.shape)}")
        if self.recurrent:
            hidden = torch.zeros(*state.shape[:2], self.n_agents, self.config.rnn_hidden)
            return self.greedy_step(state, last_actions, hidden, runs)[0]
        rows, (s, la) = self._all_runs(runs, state, last_actions)
        if self.n_runs == 1:  # the learner itself: the plain kernels
            return self._learners[0].greedy_actions(s[0], la[0]).unsqueeze(0).cpu()
        if "greedy" not in self._fns:
            self._fns["greedy"] = vmap(self._greedy_one)
        b_params = self._b_views(self.b_flat) if self._behaviour is not None else {}
        return self._fns["greedy"](self._agents_params(), b_params, s, la)[rows].cpu()

    @torch.no_grad()
    def greedy_step(self, state: torch.Tensor, last_actions: torch.Tensor, hidden: torch.Tensor,
                    runs: Sequence[int] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Recurrent agents: each run's greedy actions ``(R', B, N)`` and next hidden state
        ``(R', B, N, H)`` from ``hidden (R', B, N, H)`` (on the CPU)."""
        if not self.recurrent:
            raise ValueError("greedy_step is for recurrent agents (LearnerConfig.agent='gru')")
        rows, (s, la, h) = self._all_runs(runs, state, last_actions, hidden)
        if self.n_runs == 1:
            a, h2 = self._learners[0].greedy_step(s[0], la[0], h[0])
            return a.unsqueeze(0).cpu(), h2.unsqueeze(0).cpu()
        if "greedy_step" not in self._fns:
            self._fns["greedy_step"] = vmap(self._greedy_step_one)
        a, h2 = self._fns["greedy_step"](self._agents_params(), s, la, h)
        return a[rows].cpu(), h2[rows].cpu()

    # ------------------------------------------------------------------ training
    def _loss_kwargs(self) -> dict[str, Any]:
        """The loss's keyword arguments but ``allowed`` (built once)."""
        if "kwargs" not in self._fns:
            self._fns["kwargs"] = {  # type: ignore[assignment]
                "config": self.config, "mixer_cls": self.mixer_cls,
                "avail_actions": self.avail_actions,
                "joint": (self._learners[0].joint_actions().to(self.device)
                          if self.config.cql_alpha > 0 else None)}
        return self._fns["kwargs"]  # type: ignore[return-value]

    def _loss_fn(self, has_mask: bool) -> Callable[..., Any]:
        """The per-run loss of ``(params, fields, allowed)``, ``vmap``-ed over the rows."""
        key = ("loss", has_mask)
        if key not in self._fns:
            kwargs = self._loss_kwargs()
            batch_type = self._batch_type

            def one_run(params: dict[str, torch.Tensor], fields: dict[str, torch.Tensor],
                        allowed: torch.Tensor | None) -> Any:
                return functional_call(self._nets, params, (_unchecked(batch_type, fields),),
                                       {**kwargs, "allowed": allowed}, strict=False,
                                       tie_weights=False)

            self._fns[key] = vmap(one_run, in_dims=(0, 0, None if self._behaviour is None else 0))
        return self._fns[key]

    def _stack(self, full: list[Any]) -> dict[str, torch.Tensor]:
        """The runs' batches as ``(R, ...)`` tensors per field, on the device (a missing
        mask: ones)."""
        out: dict[str, torch.Tensor] = {}
        for f in dataclasses.fields(full[0]):
            values = [getattr(b, f.name) for b in full]
            if all(v is None for v in values):
                continue
            if any(v is None for v in values):
                if f.name != "mask":  # n-step discounts: the runs share their config
                    raise ValueError(f"the runs' batches must all have {f.name} or none")
                values = [torch.ones(len(b)) if v is None else v for b, v in  # a mask for
                          zip(full, values, strict=True)]                    # some runs only
            if len(values) == 1:
                out[f.name] = values[0].unsqueeze(0).to(self.device)
            else:
                out[f.name] = torch.stack(values).to(self.device)
        return out

    def update(self, batches: Sequence[Any]) -> list[dict[str, float] | None]:
        """One gradient step of every run whose batch is not None; the others stand still.

        Args:
            batches: one minibatch per run (all of the same size; a
                :class:`~vdmadrl.marl.buffer.TransitionBatch` for feed-forward agents, a
                :class:`~vdmadrl.marl.sequences.SequenceBatch` for recurrent ones), or None
                to skip a run.
        Returns:
            Per run, :meth:`Learner.update`'s metrics (None for a skipped run).
        """
        if len(batches) != self.n_runs:
            raise ValueError(f"update needs one batch (or None) per run ({self.n_runs}), "
                             f"got {len(batches)}")
        runs = [i for i, b in enumerate(batches) if b is not None]
        if not runs:
            return [None] * self.n_runs
        # a run that sits out computes on a stand-in batch and is not stepped: every run's
        # numbers come from the same R-run kernels whoever takes part (resume is exact)
        full = [b if b is not None else batches[runs[0]] for b in batches]
        first = self._learners[0]
        self.flat_grad.zero_()
        if self.n_runs == 1:  # the learner's own modules (views of the row): plain kernels
            first._check_batch(full[0])
            batch = _to(full[0], self.device)
            fields = {f.name: getattr(batch, f.name) for f in dataclasses.fields(batch)}
            allowed = (first.support(batch.next_state, batch.actions)
                       if self._behaviour is not None else None)
            loss, metrics = self._nets(batch, **self._loss_kwargs(), allowed=allowed)
            loss, metrics = loss.unsqueeze(0), {k: v.unsqueeze(0) for k, v in metrics.items()}
        else:
            if len({len(b) for b in full}) != 1:
                raise ValueError("every run's batch must have the same size")
            if len({type(b) for b in full}) != 1:
                raise ValueError("every run's batch must be of one type")
            fields = self._stack(full)
            first._check_batch(type(full[0])(**{k: v.reshape(-1, *v.shape[2:])
                                                for k, v in fields.items()}))
            self._batch_type = type(full[0])
            params = {**self._leaves, **self._views(self.target_flat, self._target)}
            allowed = None
            if self._behaviour is not None:  # BCQ's support at s' (before the behaviour step)
                with torch.no_grad():
                    allowed = self._support(fields["next_state"], fields["actions"])
            loss, metrics = self._loss_fn("mask" in fields and fields["mask"] is not None)(
                params, fields, allowed)
        total = loss.sum() if len(runs) == self.n_runs else (loss * self._on(runs)).sum()
        with warnings.catch_warnings():  # the grads are strided views of flat_grad, by design
            warnings.filterwarnings("ignore", message="grad and param do not obey")
            total.backward()
        grad_norm = self._step(runs, self.flat_grad)
        self.last_td_abs = metrics.pop("td_abs", None)
        cols = {"loss": loss.detach(), **{k: metrics.pop(k) for k in
                                          ("td_loss", "q_tot_mean", "target_mean", "td_abs_mean")},
                "grad_norm": grad_norm, **metrics}
        if self._behaviour is not None:
            cols.update(self._update_behaviour(runs, fields, allowed))
        values = {k: v.tolist() for k, v in cols.items()}
        out: list[dict[str, float] | None] = [None] * self.n_runs
        for i in runs:
            out[i] = {k: float(v[i]) for k, v in values.items()}
        return out

    def _support(self, state: torch.Tensor, last_actions: torch.Tensor) -> torch.Tensor:
        """Every run's BCQ support ``(R, B, N, K)`` at ``(state, last_actions) (R, B, ...)``."""
        if "support" not in self._fns:
            self._fns["support"] = vmap(self._support_one)
        return self._fns["support"](self._b_views(self.b_flat), state, last_actions)

    def _update_behaviour(self, runs: list[int], fields: dict[str, torch.Tensor],
                          allowed: torch.Tensor) -> dict[str, torch.Tensor]:
        """:meth:`Learner.update`'s behaviour step of the runs ``runs``: one cross-entropy
        step of each run's behaviour model on the recorded actions, clipped by its own norm,
        row-wise Adam. Returns every run's ``bcq_loss`` and ``bcq_support`` ``(R,)``."""
        self.b_flat_grad.zero_()
        if self.n_runs == 1:  # the learner's own behaviour model (views of the row)
            lr, m = self._learners[0], fields.get("mask")
            bc = losses.bcq_behaviour_loss(lr.behaviour_logits(fields["state"],
                                                               fields["last_actions"]),
                                           fields["actions"], m)
            frac = allowed.sum(dim=(1, 2)).to(fields["state"].dtype) / self.avail_actions.sum()
            bc_loss, support = bc.unsqueeze(0), losses.masked_mean(frac, m).unsqueeze(0)
        else:
            has_mask = "mask" in fields
            key = ("behaviour", has_mask)
            if key not in self._fns:
                n_avail = self.avail_actions.sum()

                def one_run(b_params: dict[str, torch.Tensor], s: torch.Tensor, la: torch.Tensor,
                            a: torch.Tensor, allowed: torch.Tensor, *mask: torch.Tensor) -> Any:
                    m = mask[0] if has_mask else None
                    frac = allowed.sum(dim=(1, 2)).to(s.dtype) / n_avail
                    logits = self._behaviour_logits_one(b_params, s, la)
                    return (losses.bcq_behaviour_loss(logits, a, m),
                            losses.masked_mean(frac, m).detach())

                self._fns[key] = vmap(one_run)
            mask = [fields["mask"]] if has_mask else []
            bc_loss, support = self._fns[key](self._b_leaves, fields["state"],
                                              fields["last_actions"], fields["actions"],
                                              allowed, *mask)
        self.b_flat_grad.zero_()
        total = bc_loss.sum() if len(runs) == self.n_runs else (bc_loss * self._on(runs)).sum()
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="grad and param do not obey")
            total.backward()
        with torch.no_grad():
            g, _ = _clip_rows(self.b_flat_grad, self._b_layout, self.config.grad_clip_norm)
            self._step_rows(runs, self.b_steps, self.b_flat, g, self._b_state, "adam")
        return {"bcq_loss": bc_loss.detach(), "bcq_support": support}

    def _on(self, runs: list[int]) -> torch.Tensor:
        on = torch.zeros(self.n_runs, device=self.device)
        on[runs] = 1.0
        return on

    @torch.no_grad()
    def _step(self, runs: list[int], grad: torch.Tensor) -> torch.Tensor:
        """Clip each run's gradient by its own norm, then the optimiser step and the target
        update of the runs ``runs``. ``grad (R, P)``; returns every run's norm before
        clipping ``(R,)``."""
        cfg = self.config
        g, norm = _clip_rows(grad, self._layout, cfg.grad_clip_norm)
        self._step_rows(runs, self.opt_steps, self.flat, g, self._state, cfg.optimizer)
        self.n_updates[runs] += 1
        if cfg.target_tau is not None:
            tau = cfg.target_tau
            if len(runs) == self.n_runs:
                self.target_flat.mul_(1.0 - tau).add_(self.flat, alpha=tau)
            else:
                idx = torch.tensor(runs, device=self.device)
                self.target_flat.index_copy_(
                    0, idx, self.target_flat[idx].mul_(1.0 - tau).add_(self.flat[idx], alpha=tau))
        else:
            due = [i for i in runs if self.n_updates[i] % cfg.target_update_interval == 0]
            if due:
                self.hard_update_targets(due)
        return norm

    @torch.no_grad()
    def hard_update_targets(self, runs: Sequence[int] | None = None) -> None:
        """Copy the online agents and mixer of the runs ``runs`` (all when None) into their
        targets."""
        rows = list(range(self.n_runs)) if runs is None else list(runs)
        if len(rows) == self.n_runs:
            self.target_flat.copy_(self.flat)
        else:
            d = torch.tensor(rows, device=self.device)
            self.target_flat.index_copy_(0, d, self.flat[d])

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
            idx = torch.tensor(rows, device=self.device)
            p, st = flat[idx], {k: v[idx] for k, v in state.items()}
            self._optimizer_rows(step, p, g[idx], st, optimizer)
            flat.index_copy_(0, idx, p)
            for k, v in st.items():
                state[k].index_copy_(0, idx, v)

    def _optimizer_rows(self, step: int, p: torch.Tensor, g: torch.Tensor,
                        st: dict[str, torch.Tensor], optimizer: str) -> None:
        """torch's Adam / RMSprop (foreach, defaults otherwise) on rows at step ``step``:
        element by element the arithmetic of ``torch.optim`` (so one run alone is bit for bit
        what ``torch.optim.Adam(foreach=True)`` gives)."""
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

    def gradients(self, run: int) -> dict[str, torch.Tensor]:
        """Run ``run``'s gradient of the last step, clipped (what ``p.grad`` holds after
        ``clip_grad_norm_``), by parameter name (``agents.*``, ``mixer.*``): views, valid
        until the next step."""
        return {n: v[0] for n, v in self._views(self.flat_grad[run:run + 1],
                                                 self._online).items()}

    # ------------------------------------------------------------------ persistence
    def _optimizer_state(self, run: int, steps: np.ndarray, state: dict[str, torch.Tensor],
                         views: Callable[[torch.Tensor], dict[str, torch.Tensor]],
                         names: list[str], hyper: dict[str, Any]) -> dict[str, Any]:
        """Run ``run``'s optimiser state as ``torch.optim``'s ``state_dict()`` lays it out
        (one entry per parameter, in order; empty before the first step)."""
        step = int(steps[run])
        out: dict[int, dict[str, torch.Tensor]] = {}
        if step > 0:
            moments = {k: views(v[run:run + 1]) for k, v in state.items()}
            for j, n in enumerate(names):
                out[j] = {"step": torch.tensor(float(step)),
                          **{k: m[n][0].detach().cpu().clone() for k, m in moments.items()}}
        return {"state": out, "param_groups": [{**hyper, "params": list(range(len(names)))}]}

    def _hyper(self) -> dict[str, Any]:
        c = self.config
        if c.optimizer == "adam":
            return {"lr": c.lr, "betas": _BETAS, "eps": c.adam_eps, "weight_decay": 0}
        return {"lr": c.lr, "alpha": c.rmsprop_alpha, "eps": c.rmsprop_eps, "weight_decay": 0}

    def run_state_dict(self, run: int) -> dict[str, Any]:
        """Everything needed to continue run ``run``'s training (CPU tensors and plain
        values): :meth:`Learner.state_dict`."""
        lr = self._learners[run]
        state = {
            "format": FORMAT,
            "dims": {"n_agents": self.n_agents, "n_actions": self.n_actions,
                     "state_dim": self.state_dim},
            "seed": lr.seed,
            "config": config_to_dict(self.config),
            **{k: _cpu_state(getattr(lr, k)) for k in _MODULES},
            "optimizer": self._optimizer_state(run, self.opt_steps, self._state,
                                               lambda f: self._views(f, self._online),
                                               self._online, self._hyper()),
            "n_updates": int(self.n_updates[run]),
        }
        if self._behaviour is not None:
            state["behaviour"] = _cpu_state(lr.behaviour)
            state["behaviour_optimizer"] = self._optimizer_state(
                run, self.b_steps, self._b_state, self._b_views, self._b_names,
                {"lr": self.config.lr, "betas": _BETAS, "eps": self.config.adam_eps,
                 "weight_decay": 0})
        return state

    @torch.no_grad()
    def load_run(self, run: int, state: dict[str, Any], *, check_seed: bool = True) -> None:
        """Load a :meth:`run_state_dict` (a run's ``model.pt`` or checkpoint, written alone or
        stacked) into row ``run``; its dims, the learner's ``_checked_config`` fields (and,
        with ``check_seed``, its seed) must match.

        Raises:
            ValueError: another format, dims, config field, seed or BCQ presence.
        """
        lr = self._learners[run]
        if state.get("format") != FORMAT:
            raise ValueError(f"unsupported learner checkpoint format {state.get('format')!r}")
        dims = {"n_agents": self.n_agents, "n_actions": self.n_actions, "state_dim": self.state_dim}
        if state["dims"] != dims:
            raise ValueError(f"checkpoint dims {state['dims']} differ from this learner's {dims}")
        for key in lr._checked_config:
            saved = state["config"].get(key)
            if saved != getattr(self.config, key):
                raise ValueError(f"checkpoint {key} {saved!r} differs from "
                                 f"{getattr(self.config, key)!r}")
        if check_seed and int(state.get("seed", -1)) != self.seeds[run]:
            raise ValueError(f"run {run}: checkpoint seed {state.get('seed')!r} differs from "
                             f"{self.seeds[run]}")
        if (self._behaviour is None) != ("behaviour" not in state):
            raise ValueError("checkpoint and learner differ in having a BCQ behaviour model "
                             "(LearnerConfig.bcq_threshold)")
        for k in _MODULES:  # copies into the views: the rows change in place
            getattr(lr, k).load_state_dict(state[k])
        self._load_moments(run, state["optimizer"], self._state, self.opt_steps, self._online,
                           lambda f: self._views(f, self._online))
        if self._behaviour is not None:
            lr.behaviour.load_state_dict(state["behaviour"])
            self._load_moments(run, state["behaviour_optimizer"], self._b_state, self.b_steps,
                               self._b_names, self._b_views)
        self.n_updates[run] = int(state["n_updates"])

    def _load_moments(self, run: int, opt: dict[str, Any], state: dict[str, torch.Tensor],
                      steps: np.ndarray, names: list[str],
                      views: Callable[[torch.Tensor], dict[str, torch.Tensor]]) -> None:
        entries = opt["state"]
        if not entries:
            for v in state.values():
                v[run] = 0.0
            steps[run] = 0
            return
        if len(entries) != len(names):
            raise ValueError(f"optimizer state has {len(entries)} entries for {len(names)} "
                             "parameters")
        for k, v in state.items():
            row = views(v[run:run + 1])
            for j, n in enumerate(names):
                row[n][0].copy_(entries[j][k].reshape(row[n][0].shape))
        steps[run] = int(entries[0]["step"])


def _to(batch: Any, device: torch.device) -> Any:
    """``batch`` (a dataclass of tensors) with its tensors on ``device``."""
    if device.type == "cpu":
        return batch
    return dataclasses.replace(batch, **{
        f.name: getattr(batch, f.name).to(device) for f in dataclasses.fields(batch)
        if getattr(batch, f.name) is not None})


def _unchecked(batch_type: type, fields: dict[str, torch.Tensor]) -> Any:
    """A batch of ``batch_type`` (a dataclass) from ``fields`` without its ``__post_init__``
    checks (they read values, which ``vmap`` cannot; the core checked the batches before)."""
    batch = batch_type.__new__(batch_type)
    for f in dataclasses.fields(batch_type):
        object.__setattr__(batch, f.name, fields.get(f.name))
    return batch


_ALIGN = 16
"""Each parameter starts on a multiple of 16 floats (64 bytes, the CPU allocator's alignment)
in a row: the kernels then take the code paths (and summation orders) they take on a
parameter of its own, so one run alone is bit for bit the plain module's."""


class _Layout:
    """Where each parameter of one run lies in a row: ``starts``, ``sizes`` (elements), the
    row length ``total`` (the gaps between parameters hold zeros, which stay zero: their
    gradient is zero)."""

    def __init__(self, shapes: list[tuple[int, ...]]):
        self.shapes = shapes
        self.sizes = [int(np.prod(sh)) for sh in shapes]
        self.starts, pos = [], 0
        for n in self.sizes:
            self.starts.append(pos)
            pos += -(-n // _ALIGN) * _ALIGN
        self.total = pos

    def row(self, tensors: list[torch.Tensor]) -> torch.Tensor:
        """One run's parameters ``tensors`` (in order) as a row ``(total,)``."""
        out = torch.zeros(self.total, dtype=tensors[0].dtype, device=tensors[0].device)
        for t, a, n in zip(tensors, self.starts, self.sizes, strict=True):
            out[a:a + n] = t.reshape(-1)
        return out

    def slices(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """``(R', n_i)`` view of each parameter in ``flat (R', total)``."""
        return [flat[:, a:a + n] for a, n in zip(self.starts, self.sizes, strict=True)]

    def views(self, flat: torch.Tensor, names: list[str]) -> dict[str, torch.Tensor]:
        """Name -> ``(R', *shape)`` view of each parameter in ``flat (R', total)``."""
        r = flat.shape[0]
        return {n: v.view(r, *shp) for n, v, shp in
                zip(names, self.slices(flat), self.shapes, strict=True)}


def _leaves(views: dict[str, torch.Tensor], grads: dict[str, torch.Tensor]
            ) -> dict[str, torch.Tensor]:
    """The views as autograd leaves whose ``.grad`` are the matching views of the gradient."""
    for n, v in views.items():
        v.requires_grad_(True)
        v.grad = grads[n]
    return views


def _set_param(root: nn.Module, name: str, value: torch.Tensor, *,
               grad: torch.Tensor | None) -> None:
    """Make ``root``'s parameter ``name`` the tensor ``value`` (a view of a core row); with
    ``grad`` (a view of the gradient row) it is trained, and its ``.grad`` is ``grad``."""
    path, _, attr = name.rpartition(".")
    module = root.get_submodule(path) if path else root
    param = nn.Parameter(value, requires_grad=grad is not None)
    if grad is not None:
        param.grad = grad
    module._parameters[attr] = param


def _cpu_state(module: nn.Module) -> dict[str, torch.Tensor]:
    """``module.state_dict()`` as CPU copies (a view would save its whole row)."""
    return {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}


def _clip_rows(grad: torch.Tensor, layout: _Layout, max_norm: float
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """``clip_grad_norm_``'s arithmetic per row of ``grad (R, P)`` (parameters laid out by
    ``layout``): the norm of the per-parameter norms; ``grad`` is clipped in place. Returns
    it and each row's norm before clipping ``(R,)``.

    One row is reduced exactly as ``clip_grad_norm_`` reduces (``_foreach_norm`` of each
    parameter's gradient, then the norm of their stack), so one run alone clips to the bit
    as ``torch.nn.utils`` does; several rows are reduced along their columns (another
    summation order: the last bits differ)."""
    parts = layout.slices(grad)
    if grad.shape[0] == 1:
        norms = torch._foreach_norm([p[0] for p in parts], 2)
        norm = torch.linalg.vector_norm(torch.stack(norms), 2).reshape(1)
    else:
        per_param = torch.stack([torch.linalg.vector_norm(p, dim=1) for p in parts], dim=1)
        norm = torch.linalg.vector_norm(per_param, dim=1)
    coef = (max_norm / (norm + 1e-6)).clamp(max=1.0)
    return grad.mul_(coef.unsqueeze(1)), norm
