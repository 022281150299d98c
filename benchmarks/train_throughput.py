"""Training throughput per mixer: env steps/s of the online rollout and gradient updates/s.

For every mixer of the registry (default sizes: QMIX 32/64, WQMIX central 256x3, QPLEX 10
kernels x 3 layers, QTRAN 64, Qatten 4 heads; agents 64-64 MLPs), in ONE run:

* **env steps/s**: :func:`vdmadrl.marl.online.rollout_round` (greedy forward pass,
  epsilon-greedy draw, ``env.step``, replay insert) counted in stored transitions, once with
  one case at a time (B = 1, the paper's Algorithm 1) and once with ``--batch-cases`` cases
  in parallel, and the ratio of the two;
* **updates/s**: :meth:`vdmadrl.marl.learner.Learner.update` on replay minibatches of
  ``--batch-size`` transitions.

Each figure is wall-clock throughput with process-CPU throughput in parentheses (the machine
may be shared; CPU time is the better per-core figure). torch runs single-threaded.

Env: the toy batched env (:class:`vdmadrl.marl.games.ToyBatchedEnv`, 15-dim state padded
to the patient-state size so the networks have their real input width) until the synthetic
dataset env is wired in. With ``--data FILE.parquet --sim DIR`` (a dataset and a simulator
written by ``vdmadrl sim fit``) it uses the patient-model env
(:meth:`vdmadrl.sim.simulator.Simulator.batched_env` on the training split) instead; that
is the figure to report once those files exist.

    .venv/bin/python benchmarks/train_throughput.py
    .venv/bin/python benchmarks/train_throughput.py --mixers qmix,qplex --seconds 5
    .venv/bin/python benchmarks/train_throughput.py --data data.parquet --sim sim/
    .venv/bin/python benchmarks/train_throughput.py --stacked 1,3,5

``--stacked 1,3,5`` measures instead the aggregate gradient updates/s of R runs (seeds) of
each mixer trained as one stacked model (:class:`vdmadrl.marl.core.LearnerCore`,
one ``vmap``-ed step for all R) against the same runs trained one after another (one
``Learner`` at a time: its updates/s is the aggregate), and prints their ratio.

``--overheads R`` measures two ways of cutting the cost of that stacked step, each against
the plain float32 step in the same run (ratio > 1: faster), at R runs:

* ``compile``: the vmapped loss under ``torch.compile`` (inductor's fused C++ kernels on
  CPU; the compile time is left out, reported apart);
* ``bf16``: the loss under ``torch.autocast("cpu", dtype=torch.bfloat16)`` (the matrix
  products in bfloat16, AMX / AVX-512-BF16 where the CPU has them).

Neither is an option of the learner: the figures say whether one should be.

    .venv/bin/python benchmarks/train_throughput.py --overheads 5 --mixers vdn,cw_qmix,qplex

``--denormals RUN[,RUN...]`` measures ``TrainConfig.flush_denormal`` on trained learners: each
online run folder's ``checkpoint.pt`` (learner, optimizer state and replay buffer) is loaded,
and the same minibatches from its buffer are replayed from copies of that state with IEEE
denormals and with them flushed to zero (alternately, twice each), one learner, one thread.
It prints the fraction of the optimizer state that is denormal, updates/s both ways with the
ratio, and how far the two copies' parameters are apart after those updates.

    .venv/bin/python benchmarks/train_throughput.py --denormals runs/general/cw_qmix-online-s0

``--versus-torch R`` measures the learner core (:mod:`vdmadrl.marl.core`) against the obvious
implementation of the same update (the modules' own parameters, ``loss.backward()``,
``clip_grad_norm_``, ``torch.optim.Adam``), in one run on the same minibatches: one run (the
core's ``R = 1`` step, which every plain training takes) and ``R`` runs stacked against ``R``
plain steps one after another, each with the ratio.

    .venv/bin/python benchmarks/train_throughput.py --versus-torch 5 --mixers vdn,cw_qmix,qplex

``--central-greedy R`` measures OW-QMIX's stacked step (R runs) as the learner runs it, without
the evaluation of ``Q*_target(s, u_hat)`` that OW's weights do not read, against the step with
that evaluation forced back on (CW-QMIX needs it), on the same kind of minibatches.

    .venv/bin/python benchmarks/train_throughput.py --central-greedy 5 --mixers ow_qmix
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np
import torch

from vdmadrl.marl.buffer import ReplayBuffer
from vdmadrl.marl.config import LearnerConfig, OnlineConfig
from vdmadrl.marl.core import LearnerCore
from vdmadrl.marl.games import ToyBatchedEnv
from vdmadrl.marl.learner import Learner
from vdmadrl.marl.mixers import MIXERS
from vdmadrl.marl.online import rollout_round
from vdmadrl.marl.recurrent import make_stacked

STATE_DIM = 15


class PaddedToyEnv(ToyBatchedEnv):
    """The toy env with its 3 state features zero-padded to the patient state's 15."""

    state_dim = STATE_DIM

    def _state(self) -> np.ndarray:
        s = super()._state()
        return np.concatenate([s, np.zeros((s.shape[0], STATE_DIM - s.shape[1]), np.float32)], 1)


def make_env(batch: int, args: argparse.Namespace):
    """(env, case_ids) for B = ``batch``."""
    if args.data is not None and args.sim is not None:
        from vdmadrl.data.dataset import load_dataset
        from vdmadrl.sim.simulator import load_simulator

        df = load_dataset(args.data, split="train")
        env = load_simulator(args.sim).batched_env(df, batch)
        return env, np.asarray(env.cases.caseid)
    env = PaddedToyEnv(batch, n_actions=args.levels, min_len=args.case_len, span=1)
    return env, np.arange(max(batch, 64))


def env_steps_per_s(learner: Learner, batch: int, args: argparse.Namespace) -> tuple[float, float]:
    env, cases = make_env(batch, args)
    buf = ReplayBuffer(1_000_000, env.state_dim, env.n_agents)
    rng = np.random.default_rng(0)
    cfg = OnlineConfig()
    # warm-up round (numba compilation of the patient model, caches), not timed
    rollout_round(env, learner, np.resize(cases, batch), np.ones(batch, bool), config=cfg,
                  first_episode=0, rng=rng, env_seed=0, buffer=buf)
    n, i = 0, 0
    w0, c0 = time.perf_counter(), time.process_time()
    while True:
        ids = np.resize(np.roll(cases, -i * batch), batch)
        eps = rollout_round(env, learner, ids, np.ones(batch, bool), config=cfg, first_episode=i,
                            rng=rng, env_seed=i, buffer=buf)
        n += sum(int(e["length"]) for e in eps)
        i += 1
        w = time.perf_counter() - w0
        if w >= args.seconds:
            break
    return n / w, n / max(time.process_time() - c0, 1e-9)


def updates_per_s(learner: Learner, args: argparse.Namespace, state_dim: int) -> tuple[float, float]:
    rng = np.random.default_rng(0)
    m = 10_000
    buf = ReplayBuffer(m, state_dim, 2)
    buf.add(state=rng.standard_normal((m, state_dim)).astype(np.float32),
            actions=rng.integers(0, learner.n_actions, (m, 2)),
            last_actions=rng.integers(0, learner.n_actions, (m, 2)),
            reward=rng.random(m).astype(np.float32),
            next_state=rng.standard_normal((m, state_dim)).astype(np.float32),
            terminated=np.zeros(m, bool), truncated=rng.random(m) < 0.01)
    learner.update(buf.sample(args.batch_size, rng))  # warm-up
    n = 0
    w0, c0 = time.perf_counter(), time.process_time()
    while time.perf_counter() - w0 < args.seconds or n < 5:
        learner.update(buf.sample(args.batch_size, rng))
        n += 1
    w = time.perf_counter() - w0
    return n / w, n / max(time.process_time() - c0, 1e-9)


def _filled_buffer(rng: np.random.Generator, state_dim: int, n_actions: int) -> ReplayBuffer:
    m = 10_000
    buf = ReplayBuffer(m, state_dim, 2)
    buf.add(state=rng.standard_normal((m, state_dim)).astype(np.float32),
            actions=rng.integers(0, n_actions, (m, 2)),
            last_actions=rng.integers(0, n_actions, (m, 2)),
            reward=rng.random(m).astype(np.float32),
            next_state=rng.standard_normal((m, state_dim)).astype(np.float32),
            terminated=np.zeros(m, bool), truncated=rng.random(m) < 0.01)
    return buf


def _wrap_loss(st: LearnerCore, how: str) -> None:
    """Run ``st``'s vmapped loss under ``torch.compile`` (``how="compile"``) or bfloat16
    autocast (``"bf16"``); ``"eager"`` leaves it as it is."""
    if how == "eager":
        return
    plain = st._loss_fn
    wrapped: dict[bool, object] = {}

    def loss_fn(has_mask: bool):
        if has_mask not in wrapped:
            fn = plain(has_mask)
            if how == "compile":
                wrapped[has_mask] = torch.compile(fn, dynamic=False)
            else:
                def autocast(*a, fn=fn):
                    with torch.autocast("cpu", dtype=torch.bfloat16):
                        return fn(*a)
                wrapped[has_mask] = autocast
        return wrapped[has_mask]

    st._loss_fn = loss_fn  # type: ignore[method-assign]


def stacked_updates_per_s(name: str, n_runs: int, args: argparse.Namespace,
                          how: str = "eager") -> tuple[float, float, float]:
    """Aggregate updates/s (wall, CPU) of ``n_runs`` runs stacked: each has its own buffer and
    replay generator, and one stacked step updates all of them (its loss run as ``how``,
    :func:`_wrap_loss`); and the seconds of the warm-up (which compiles), not timed."""
    st = make_stacked(n_agents=2, n_actions=args.levels, state_dim=STATE_DIM,
                      config=LearnerConfig(mixer=name), seeds=range(n_runs))
    _wrap_loss(st, how)
    rngs = [np.random.default_rng(r) for r in range(n_runs)]
    bufs = [_filled_buffer(g, STATE_DIM, args.levels) for g in rngs]

    def step() -> None:
        st.update([b.sample(args.batch_size, g) for b, g in zip(bufs, rngs, strict=True)])

    t0 = time.perf_counter()
    for _ in range(3):  # warm-up (and compile)
        step()
    warmup_s = time.perf_counter() - t0
    n = 0
    w0, c0 = time.perf_counter(), time.process_time()
    while time.perf_counter() - w0 < args.seconds or n < 5:
        step()
        n += 1
    w = time.perf_counter() - w0
    return n_runs * n / w, n_runs * n / max(time.process_time() - c0, 1e-9), warmup_s


def _machine() -> str:
    """The tail of every header: torch's version, its one thread, the CPU."""
    return f"torch {torch.__version__}, 1 thread | {platform.processor() or platform.machine()}"


def stacked_main(args: argparse.Namespace) -> list[dict]:
    sizes = [int(r) for r in args.stacked.split(",")]
    print(f"vdmadrl stacked training throughput | aggregate gradient updates/s of R runs, wall "
          f"(CPU) | minibatch {args.batch_size} | K={args.levels} | state {STATE_DIM} | "
          f"{_machine()}")
    head = f"{'mixer':8s} {'one after another':>19s}"
    for r in sizes:
        head += f" {'stacked R=' + str(r):>19s} {'ratio':>5s}"
    print(head)
    rows = []
    for name in args.mixers.split(","):
        learner = Learner(n_agents=2, n_actions=args.levels, state_dim=STATE_DIM,
                          config=LearnerConfig(mixer=name), seed=0)
        seq = updates_per_s(learner, args, STATE_DIM)
        line = f"{name:8s} {seq[0]:8.1f} ({seq[1]:8.1f})"
        row: dict = {"mixer": name, "sequential": seq}
        for r in sizes:
            up = stacked_updates_per_s(name, r, args)
            row[f"stacked_{r}"] = up
            line += f" {up[0]:8.1f} ({up[1]:8.1f}) {up[0] / seq[0]:5.2f}"
        print(line, flush=True)
        rows.append(row)
    return rows


def matmul_gflops(dtype: torch.dtype, m: int = 128, k: int = 256, n: int = 256,
                  reps: int = 300) -> float:
    """GFLOP/s (CPU time) of one ``(m, k) @ (k, n)`` product in ``dtype``: the peak the
    learner's widest layers (WQMIX's 256-wide central Q*) could reach on this core."""
    a, w = torch.randn(m, k, dtype=dtype), torch.randn(k, n, dtype=dtype)
    for _ in range(10):
        a @ w
    c0 = time.process_time()
    for _ in range(reps):
        a @ w
    return 2 * m * k * n * reps / max(time.process_time() - c0, 1e-9) / 1e9


def overheads_main(args: argparse.Namespace) -> list[dict]:
    r = int(args.overheads)
    print(f"one 128 x 256 x 256 product: float32 {matmul_gflops(torch.float32):.0f} GFLOP/s, "
          f"bfloat16 {matmul_gflops(torch.bfloat16):.0f} GFLOP/s (CPU time)")
    print(f"vdmadrl stacked-step overheads | aggregate gradient updates/s of R={r} stacked runs, "
          f"wall (CPU) | minibatch {args.batch_size} | K={args.levels} | {_machine()}")
    print(f"{'mixer':8s} {'float32 eager':>19s} {'torch.compile':>19s} {'ratio':>5s} "
          f"{'compile s':>9s} {'bf16 autocast':>19s} {'ratio':>5s}")
    rows = []
    for name in args.mixers.split(","):
        row: dict = {"mixer": name}
        for how in ("eager", "compile", "bf16"):
            row[how] = stacked_updates_per_s(name, r, args, how)
        e, c, b = row["eager"], row["compile"], row["bf16"]
        print(f"{name:8s} {e[0]:8.1f} ({e[1]:8.1f}) {c[0]:8.1f} ({c[1]:8.1f}) {c[0] / e[0]:5.2f} "
              f"{c[2]:9.1f} {b[0]:8.1f} ({b[1]:8.1f}) {b[0] / e[0]:5.2f}",
              flush=True)
        rows.append(row)
    return rows


def central_greedy_main(args: argparse.Namespace) -> list[dict]:
    """OW-QMIX's update with and without the evaluation of ``Q*_target(s, u_hat)`` that its
    weights do not read (``weighting_needs_central_greedy``): R stacked runs, the same
    minibatches each way."""
    r = int(args.central_greedy)
    print(f"vdmadrl WQMIX update | aggregate gradient updates/s of R={r} stacked runs, wall (CPU)"
          f" | minibatch {args.batch_size} | K={args.levels} | {_machine()}")
    print(f"{'mixer':8s} {'skipped (ours)':>19s} {'evaluated':>19s} {'ratio':>5s}")
    rows = []
    for name in args.mixers.split(","):
        cls = MIXERS[name]
        if not getattr(cls, "has_central_q", False) or cls.weighting_needs_central_greedy:
            continue
        skipped = stacked_updates_per_s(name, r, args)
        cls.weighting_needs_central_greedy = True
        try:
            evaluated = stacked_updates_per_s(name, r, args)
        finally:
            cls.weighting_needs_central_greedy = False  # the class's own value
        print(f"{name:8s} {skipped[0]:8.1f} ({skipped[1]:8.1f}) {evaluated[0]:8.1f} "
              f"({evaluated[1]:8.1f}) {skipped[0] / evaluated[0]:5.2f}", flush=True)
        rows.append({"mixer": name, "skipped": skipped, "evaluated": evaluated})
    return rows


def _denormal_fraction(learner) -> float:
    state = [v.flatten() for st in learner.state_dict()["optimizer"]["state"].values()
             for v in st.values()
             if torch.is_tensor(v) and v.dim() > 0 and v.is_floating_point()]
    v = torch.cat(state)
    return float(((v != 0) & (v.abs() < torch.finfo(v.dtype).tiny)).float().mean())


def denormals_main(args: argparse.Namespace) -> list[dict]:
    import copy

    from vdmadrl.io import load_torch, read_json
    from vdmadrl.marl.config import TrainConfig, config_from_dict
    from vdmadrl.marl.recurrent import make_learner, replay_buffer
    from vdmadrl.marl.train import flushed_denormals

    print(f"flush_denormal on trained learners | updates/s, wall (CPU) | minibatch "
          f"{args.batch_size} | {_machine()}")
    print(f"{'run':36s} {'denormal':>8s} {'IEEE':>19s} {'flushed':>19s} {'ratio':>5s} "
          f"{'max |dparam|':>12s}")
    rows = []
    for run in args.denormals.split(","):
        run = Path(run)
        config = config_from_dict(TrainConfig, read_json(run / "config.json", what="run config"))
        ckpt = load_torch(run / "checkpoint.pt")
        if "buffer" not in ckpt:
            raise SystemExit(f"{run}: an online run's checkpoint (with its replay buffer) is "
                             f"needed")
        dims = ckpt["dims"]
        learner = make_learner(**dims, config=config.learner, seed=0)
        learner.load_state_dict(ckpt["learner"])
        buf = replay_buffer(config.learner, config.online.buffer_capacity, dims["state_dim"],
                            dims["n_agents"])
        buf.load_state_dict(ckpt["buffer"])
        rng = np.random.default_rng(0)
        batches = [buf.sample(args.batch_size, rng) for _ in range(args.denormal_updates)]

        def replay(flush: bool, learner=learner, batches=batches):
            lc = copy.deepcopy(learner)
            with flushed_denormals(flush):
                for b in batches[:10]:  # warm-up
                    lc.update(b)
                w0, c0 = time.perf_counter(), time.process_time()
                for b in batches[10:]:
                    lc.update(b)
                w, c = time.perf_counter() - w0, time.process_time() - c0
            n = len(batches) - 10
            return n / w, n / max(c, 1e-9), lc

        ieee, flushed = replay(False), replay(True)
        ieee2, flushed2 = replay(False), replay(True)
        best_i = max(ieee[:2], ieee2[:2])
        best_f = max(flushed[:2], flushed2[:2])
        diff = max(float((a - b).detach().abs().max()) for a, b in
                   zip(ieee[2].params, flushed[2].params, strict=True))
        frac = _denormal_fraction(learner)
        print(f"{str(run)[-36:]:36s} {frac:8.1%} {best_i[0]:8.1f} ({best_i[1]:8.1f}) "
              f"{best_f[0]:8.1f} ({best_f[1]:8.1f}) {best_f[0] / best_i[0]:5.2f} {diff:12.2e}",
              flush=True)
        rows.append({"run": str(run), "denormal": frac, "ieee": best_i, "flushed": best_f,
                     "max_param_diff": diff})
    return rows


class _TorchStep:
    """The obvious implementation of one run's update, for comparison with the learner core:
    the learner's modules with parameters of their own, the same pure loss (``td_loss``),
    ``loss.backward()``, ``clip_grad_norm_``, ``torch.optim.Adam(foreach=True)``, a hard
    target copy every ``target_update_interval`` steps."""

    def __init__(self, config: LearnerConfig, n_actions: int, seed: int):
        from vdmadrl.marl.learner import td_loss

        self.loss = td_loss
        self.lr = Learner(n_agents=2, n_actions=n_actions, state_dim=STATE_DIM, config=config,
                          seed=seed)  # its core is never made: the modules keep their own
        self.params = [*self.lr.agents.parameters(), *self.lr.mixer.parameters()]
        self.opt = torch.optim.Adam(self.params, lr=config.lr, eps=config.adam_eps,
                                    foreach=True)
        self.n = 0

    def update(self, batch) -> None:
        lr = self.lr
        loss, _ = self.loss(lr.nets, batch, config=lr.config, mixer_cls=lr.mixer_cls,
                            avail_actions=lr.avail_actions)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.params, lr.config.grad_clip_norm)
        self.opt.step()
        self.n += 1
        if self.n % lr.config.target_update_interval == 0:
            lr.target_agents.load_state_dict(lr.agents.state_dict())
            lr.target_mixer.load_state_dict(lr.mixer.state_dict())


def versus_torch_main(args: argparse.Namespace) -> list[dict]:
    """The learner core against the obvious torch implementation (:class:`_TorchStep`), in one
    run, on the same minibatches, in alternating blocks of ``--seconds`` / 4 (so a load that
    comes and goes falls on both sides): one run (``Learner.update``, the core's ``R = 1``
    step) against the plain step, and ``R`` runs stacked against ``R`` plain steps one after
    another. Aggregate updates/s, CPU time (the machine may be shared), and the ratios."""
    r = int(args.versus_torch)
    print(f"vdmadrl learner core vs torch.optim | updates/s (CPU time), alternating blocks | "
          f"minibatch {args.batch_size} | K={args.levels} | R={r} | {_machine()}")
    print(f"{'mixer':8s} {'torch, 1 run':>13s} {'core, R=1':>10s} {'ratio':>5s} "
          f"{'torch, R one by one':>20s} {'core, R stacked':>16s} {'ratio':>5s}")
    rows = []
    for name in args.mixers.split(","):
        ups = _versus_torch(name, r, args)
        print(f"{name:8s} {ups['torch1']:13.1f} {ups['core1']:10.1f} "
              f"{ups['core1'] / ups['torch1']:5.2f} {ups['torchR']:20.1f} {ups['coreR']:16.1f} "
              f"{ups['coreR'] / ups['torchR']:5.2f}", flush=True)
        rows.append({"mixer": name, **ups})
    return rows


def _versus_torch(name: str, r: int, args: argparse.Namespace) -> dict[str, float]:
    """Updates/s (CPU time) of the four sides of :func:`versus_torch_main` for one mixer."""
    cfg = LearnerConfig(mixer=name)
    rngs = [np.random.default_rng(k) for k in range(r)]
    bufs = [_filled_buffer(g, STATE_DIM, args.levels) for g in rngs]
    plain = [_TorchStep(cfg, args.levels, seed=k) for k in range(r)]
    one = Learner(n_agents=2, n_actions=args.levels, state_dim=STATE_DIM, config=cfg, seed=0)
    stacked = make_stacked(n_agents=2, n_actions=args.levels, state_dim=STATE_DIM, config=cfg,
                           seeds=range(r))
    n = args.batch_size
    sides = {
        "torch1": (lambda: plain[0].update(bufs[0].sample(n, rngs[0])), 1),
        "core1": (lambda: one.update(bufs[0].sample(n, rngs[0])), 1),
        "torchR": (lambda: [p.update(b.sample(n, g)) for p, b, g in zip(plain, bufs, rngs,
                                                                         strict=True)], r),
        "coreR": (lambda: stacked.update([b.sample(n, g) for b, g in zip(bufs, rngs,
                                                                         strict=True)]), r),
    }
    cpu = dict.fromkeys(sides, 0.0)
    done = dict.fromkeys(sides, 0)
    for fn, _ in sides.values():  # warm-up
        for _ in range(3):
            fn()
    block = args.seconds / 4
    for _ in range(4):
        for key, (fn, runs) in sides.items():
            c0 = time.process_time()
            while time.process_time() - c0 < block:
                fn()
                done[key] += runs
            cpu[key] += time.process_time() - c0
    return {k: done[k] / cpu[k] for k in sides}


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mixers", default=",".join(MIXERS), help="comma-separated registry keys")
    ap.add_argument("--batch-cases", type=int, default=16, help="B cases rolled out together")
    ap.add_argument("--batch-size", type=int, default=128, help="transitions per update")
    ap.add_argument("--seconds", type=float, default=2.0, help="minimum time per figure")
    ap.add_argument("--levels", type=int, default=5, help="action levels K (toy env)")
    ap.add_argument("--case-len", type=int, default=200, help="steps per toy case")
    ap.add_argument("--data", type=Path, default=None, help="dataset Parquet (with --sim)")
    ap.add_argument("--sim", type=Path, default=None, help="simulator directory (with --data)")
    ap.add_argument("--stacked", default=None, metavar="R,R,...",
                    help="measure R runs trained as one stacked model vs one after another")
    ap.add_argument("--overheads", default=None, metavar="R",
                    help="the stacked step of R runs under torch.compile and bf16 autocast")
    ap.add_argument("--denormals", default=None, metavar="RUN,RUN,...",
                    help="flush_denormal on the learners of trained online runs' checkpoints")
    ap.add_argument("--denormal-updates", type=int, default=400,
                    help="minibatches replayed each way (--denormals)")
    ap.add_argument("--versus-torch", default=None, metavar="R",
                    help="the learner core (one run, and R stacked) against the plain "
                         "torch.optim step")
    ap.add_argument("--central-greedy", default=None, metavar="R",
                    help="OW-QMIX's update (R stacked runs) without vs with the unread Q* pass")
    args = ap.parse_args(argv)
    if args.versus_torch is not None:
        torch.set_num_threads(1)
        return versus_torch_main(args)
    if args.central_greedy is not None:
        torch.set_num_threads(1)
        return central_greedy_main(args)
    if args.denormals is not None:
        torch.set_num_threads(1)
        return denormals_main(args)
    if args.overheads is not None:
        torch.set_num_threads(1)
        return overheads_main(args)
    if args.stacked is not None:
        torch.set_num_threads(1)
        return stacked_main(args)
    if (args.data is None) != (args.sim is None):
        ap.error("--data and --sim go together")
    for p in (args.data, args.sim):
        if p is not None and not p.exists():
            ap.error(f"{p} does not exist")
    torch.set_num_threads(1)
    env1, _ = make_env(1, args)
    env_name = "patient-model env" if args.data else "toy env (state padded to 15)"
    print(f"vdmadrl train throughput | {env_name} | K={env1.n_actions} | B={args.batch_cases} "
          f"| minibatch {args.batch_size} | {_machine()}")
    print(f"{'mixer':8s} {'env steps/s B=1':>22s} {'env steps/s B=' + str(args.batch_cases):>22s}"
          f" {'ratio':>6s} {'updates/s':>20s} {'ms/update':>9s}")
    rows = []
    for name in args.mixers.split(","):
        learner = Learner(n_agents=env1.n_agents, n_actions=env1.n_actions,
                          state_dim=env1.state_dim, config=LearnerConfig(mixer=name), seed=0)
        s1 = env_steps_per_s(learner, 1, args)
        sb = env_steps_per_s(learner, args.batch_cases, args)
        up = updates_per_s(learner, args, env1.state_dim)
        rows.append({"mixer": name, "env_steps_s_b1": s1, "env_steps_s_batched": sb,
                     "updates_s": up})
        print(f"{name:8s} {s1[0]:10.0f} ({s1[1]:9.0f}) {sb[0]:10.0f} ({sb[1]:9.0f}) "
              f"{sb[0] / s1[0]:6.1f} {up[0]:8.1f} ({up[1]:8.1f}) {1e3 / up[0]:9.2f}")
    return rows


if __name__ == "__main__":
    main()
