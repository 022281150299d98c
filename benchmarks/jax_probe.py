"""Probe: the learner update in JAX/XLA (jit, vmap over R runs) vs the project's torch core.

A measurement, not a second implementation to train with. For each mixer and each R it

1. builds the project's learner core, ``vdmadrl.marl.recurrent.make_stacked(n_agents=2,
   n_actions=5, state_dim=15, config=LearnerConfig(mixer=NAME), seeds=range(R))``, with one
   replay of 10,000 random transitions per run (``benchmarks/train_throughput.py``'s
   ``_filled_buffer``) and minibatches of 128;
2. copies every run's parameters (``LearnerCore.run_state_dict``: agents, mixer and their
   targets) into a JAX pytree of ``(R, ...)`` arrays and runs the same update there: the
   feed-forward agents and the mixer (``learner.mixing_loss``'s terms for VDN, QMIX-style,
   CW-/OW-QMIX and QPLEX), the double-Q target (online agents pick ``u'``, targets value it),
   the gradient clipped by each run's own L2 norm (``core._clip_rows``, 10.0), torch's Adam
   arithmetic (``core._optimizer_rows``, lr 5e-4), and the hard target copy every 200 of a
   run's updates; the whole step (loss, grad, clip, Adam, target copy) is one ``jax.jit`` of
   a ``jax.vmap`` over the runs, its state donated;
3. checks the two against each other: 5 updates of both on the same minibatches, then the
   largest absolute difference of the per-update metrics (loss, td_loss, q_tot_mean, ...,
   grad_norm) and of the parameters (online and target), next to how far the parameters
   moved in those 5 updates;
4. times both, in alternating blocks within this process (so a load that comes and goes
   falls on both), by process CPU time, each side sampling its R minibatches and taking one
   step per iteration (the torch side is ``LearnerCore.update``, metrics returned as
   floats; the JAX side fetches its metrics to the host every step as well). Compile time
   (the first call: trace + XLA compile + one step) is reported apart.

In float32 the two sides round differently (other summation orders in the matrix products),
so after a few updates the parameters agree to ~1e-6 except where a ReLU pre-activation or
an ``abs()`` argument lies within rounding of 0 for some sample (one was 3e-8, CW-QMIX, R=5):
that unit's gradient then differs by that sample's share, and Adam, which normalises each
entry, turns it into a parameter difference of up to ~lr. ``--float64`` runs the check alone
with both sides in float64 (torch's default dtype, jax's x64), where no kink is that close:
what is left there is the arithmetic (it agrees to ~1e-15).

Run single-threaded on both sides (``torch.set_num_threads(1)``; XLA's flags are set below
before jax is imported unless ``XLA_FLAGS`` is already set), e.g.::

    taskset -c 0 python benchmarks/jax_probe.py --mixers cw_qmix,ow_qmix,vdn,qplex --runs 1,5
    taskset -c 0 python benchmarks/jax_probe.py --float64

Needs jax (CPU): ``pip install jax==0.10.2``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_throughput import STATE_DIM, _filled_buffer

from vdmadrl.marl.config import LearnerConfig
from vdmadrl.marl.recurrent import make_stacked

N_AGENTS, N_ACTIONS = 2, 5
_MODULES = ("agents", "mixer", "target_agents", "target_mixer")
_BETAS = (0.9, 0.999)


def _import_jax():
    """jax and jax.numpy, single-threaded on the CPU (XLA_FLAGS set before the import)."""
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false "
                                       "intra_op_parallelism_threads=1")
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    try:
        import jax
        import jax.numpy as jnp
    except ImportError:
        raise SystemExit("benchmarks/jax_probe.py needs jax: pip install jax==0.10.2") from None
    return jax, jnp


jax, jnp = _import_jax()


# ---------------------------------------------------------------------------- the networks
# Each function takes one run's parameters of one module, keyed as that module's
# state_dict (``mlp.layers.0.weight``, ``hyper_w1.0.weight``, ...), so the online and the
# target networks share the code.

def _linear(p: dict, name: str, x):
    """``nn.Linear``: ``x W^T + b``."""
    return x @ p[name + ".weight"].T + p[name + ".bias"]


def _grouped_mlp(p: dict, prefix: str, x):
    """``networks.GroupedMLP``: ``x (G, B, in) -> (G, B, out)``, ReLU between layers."""
    n = sum(1 for k in p if k.startswith(prefix) and k.endswith(".weight"))
    for i in range(n):
        x = x @ p[f"{prefix}{i}.weight"]
        if f"{prefix}{i}.bias" in p:
            x = x + p[f"{prefix}{i}.bias"]
        if i < n - 1:
            x = jax.nn.relu(x)
    return x


def _agent_qs(p: dict, state, last_actions, prefix: str = ""):
    """``networks.AgentQNetworks`` (one MLP per agent): ``(B, S), (B, N) -> (B, N, K)``;
    last action -1 is a zero one-hot (``jax.nn.one_hot`` of -1 is all zeros)."""
    b = state.shape[0]
    last_oh = jax.nn.one_hot(last_actions, N_ACTIONS, dtype=state.dtype)       # (B, N, K)
    x = jnp.concatenate([jnp.broadcast_to(state[:, None, :], (b, N_AGENTS, state.shape[1])),
                         last_oh], axis=-1)
    return _grouped_mlp(p, prefix + "mlp.layers.", x.transpose(1, 0, 2)).transpose(1, 0, 2)


def _seq2(p: dict, name: str, x):
    """``nn.Sequential(Linear, ReLU, Linear)`` (indices 0 and 2)."""
    return _linear(p, name + ".2", jax.nn.relu(_linear(p, name + ".0", x)))


def _qmix(p: dict, agent_qs, state, actions_oh, max_qs):
    """``mixers.qmix.QMixer.mix``."""
    b, e = agent_qs.shape[0], p["hyper_b1.bias"].shape[0]
    w1 = jnp.abs(_seq2(p, "hyper_w1", state)).reshape(b, N_AGENTS, e)
    b1 = _linear(p, "hyper_b1", state).reshape(b, 1, e)
    hidden = jax.nn.elu(agent_qs[:, None, :] @ w1 + b1)                           # (B, 1, E)
    w2 = jnp.abs(_seq2(p, "hyper_w2", state)).reshape(b, e, 1)
    return (hidden @ w2).reshape(b) + _seq2(p, "value", state).reshape(b)


def _vdn(p: dict, agent_qs, state, actions_oh, max_qs):
    """``mixers.vdn.VDNMixer.mix``."""
    return agent_qs.sum(axis=1)


def _qplex(p: dict, agent_qs, state, actions_oh, max_qs):
    """``mixers.qplex.QPLEXMixer.mix`` (lambdas and transform)."""
    b = state.shape[0]
    kn = p["key_extractor.layers.0.weight"].shape[0]
    w = jnp.abs(_seq2(p, "hyper_w", state)) + 1e-10
    bias = _seq2(p, "hyper_b", state)
    q_t = w * agent_qs + bias
    v_t = w * max_qs + bias
    adv = jax.lax.stop_gradient(q_t - v_t)
    xs = jnp.broadcast_to(state[None], (kn, b, state.shape[1]))
    xa = jnp.concatenate([state, actions_oh.reshape(b, -1)], axis=1)
    xa = jnp.broadcast_to(xa[None], (kn, b, xa.shape[1]))
    key = jnp.abs(_grouped_mlp(p, "key_extractor.layers.", xs)) + 1e-10          # (Kn, B, 1)
    agent_gate = jax.nn.sigmoid(_grouped_mlp(p, "agent_extractor.layers.", xs))  # (Kn, B, N)
    action_gate = jax.nn.sigmoid(_grouped_mlp(p, "action_extractor.layers.", xa))
    lam = (key * agent_gate * action_gate).sum(axis=0)
    return q_t.sum(axis=1) + ((lam - 1.0) * adv).sum(axis=1)


def _central_mix(p: dict, central_chosen, state):
    """``WeightedQMixer.central_mix``: Q*(s, u) from the chosen central utilities."""
    x = jnp.concatenate([state, central_chosen], axis=1)
    h = x
    for i in (0, 2, 4):
        h = jax.nn.relu(_linear(p, f"central_net.{i}", h))
    return (_linear(p, "central_net.6", h) + _seq2(p, "central_value", state))[:, 0]


def _gather(q, a):
    """``q (B, N, K)`` at ``a (B, N)`` -> ``(B, N)``."""
    return jnp.take_along_axis(q, a[..., None], axis=2)[..., 0]


def _central_q(p: dict, state, last_actions, actions):
    """``WeightedQMixer.central_q``."""
    qs = _agent_qs(p, state, last_actions, prefix="central_agents.")
    return _central_mix(p, _gather(qs, actions), state)


MIXERS = {"vdn": _vdn, "qmix": _qmix, "cw_qmix": _qmix, "ow_qmix": _qmix, "qplex": _qplex}


# ---------------------------------------------------------------------------- the update
def make_loss(name: str, cfg: LearnerConfig):
    """One run's loss ``(params, target, batch) -> (loss, metrics)``: ``learner.td_loss`` and
    ``mixing_loss`` for the mixer ``name`` (no mask: plain means)."""
    mix = MIXERS[name]
    central = name in ("cw_qmix", "ow_qmix")
    gamma, alpha = cfg.gamma, cfg.wqmix_alpha

    def loss_fn(params, target, batch):
        s, a, la, s2 = batch["state"], batch["actions"], batch["last_actions"], batch["next_state"]
        ag, mx = params["agents"], params["mixer"]
        tag, tmx = target["agents"], target["mixer"]
        q = _agent_qs(ag, s, la)                                                  # (B, N, K)
        q2_target = _agent_qs(tag, s2, a)
        q2_select = jax.lax.stop_gradient(_agent_qs(ag, s2, a))
        chosen = _gather(q, a)
        q_d = jax.lax.stop_gradient(q)
        max_now, greedy_now = q_d.max(axis=-1), q_d.argmax(axis=-1)
        greedy_next = q2_select.argmax(axis=-1)
        if central:
            next_value = _central_q(tmx, s2, a, greedy_next)
        else:
            next_value = mix(tmx, _gather(q2_target, greedy_next), s2,
                             jax.nn.one_hot(greedy_next, N_ACTIONS), q2_target.max(axis=-1))
        not_done = 1.0 - batch["terminated"].astype(s.dtype)
        y = jax.lax.stop_gradient(batch["reward"] + gamma * not_done * next_value)
        q_tot = mix(mx, chosen, s, jax.nn.one_hot(a, N_ACTIONS), max_now)
        metrics = {}
        if central:
            central_qs = _agent_qs(mx, s, la, prefix="central_agents.")
            q_star = _central_mix(mx, _gather(central_qs, a), s)
            q_tot_d = jax.lax.stop_gradient(q_tot)
            if name == "cw_qmix":
                is_greedy = (a == greedy_now).all(axis=1)
                central_greedy = _central_q(tmx, s, la, greedy_now)
                w = jnp.where(is_greedy | (y > central_greedy), 1.0, alpha)
            else:  # ow_qmix
                w = jnp.where(q_tot_d < y, 1.0, alpha)
            td = jnp.mean(w * (q_tot - y) ** 2)
            central_loss = jnp.mean((q_star - y) ** 2)
            loss = td + central_loss
            metrics.update(central_loss=central_loss, weight_mean=jnp.mean(w))
        else:
            td = jnp.mean((q_tot - y) ** 2)
            loss = td
        q_tot_d = jax.lax.stop_gradient(q_tot)
        metrics.update(td_loss=td, q_tot_mean=q_tot_d.mean(), target_mean=y.mean(),
                       td_abs_mean=jnp.abs(q_tot_d - y).mean())
        return loss, metrics

    return loss_fn


def make_update(name: str, cfg: LearnerConfig):
    """The jitted step of every run: ``(state, batch) -> (state, metrics)`` where ``state``
    holds ``params``/``target`` (``{"agents": ..., "mixer": ...}``), Adam's ``m``/``v``, the
    step counts (all leading ``R``) and is donated."""
    loss_fn = make_loss(name, cfg)
    b1, b2 = _BETAS
    lr, eps, max_norm, every = cfg.lr, cfg.adam_eps, cfg.grad_clip_norm, cfg.target_update_interval

    def one_run(state, batch):
        (loss, metrics), g = jax.value_and_grad(loss_fn, has_aux=True)(
            state["params"], state["target"], batch)
        leaves = jax.tree.leaves(g)
        # core._clip_rows: the norm of the per-parameter norms, coefficient clamped at 1
        norm = jnp.linalg.norm(jnp.stack([jnp.linalg.norm(x.ravel()) for x in leaves]))
        coef = jnp.minimum(max_norm / (norm + 1e-6), 1.0)
        g = jax.tree.map(lambda x: x * coef, g)
        step = state["step"] + 1
        # core._optimizer_rows: torch.optim.Adam's arithmetic (lerp, addcmul, addcdiv)
        m = jax.tree.map(lambda m_, g_: m_ + (1 - b1) * (g_ - m_), state["m"], g)
        v = jax.tree.map(lambda v_, g_: v_ * b2 + (1 - b2) * g_ * g_, state["v"], g)
        stepf = step.astype(norm.dtype)
        bc1, bc2_sqrt = 1 - b1**stepf, jnp.sqrt(1 - b2**stepf)
        params = jax.tree.map(lambda p_, m_, v_: p_ - (lr / bc1) * (m_ / (jnp.sqrt(v_) / bc2_sqrt
                                                                           + eps)),
                              state["params"], m, v)
        n_updates = state["n_updates"] + 1
        due = n_updates % every == 0
        target = jax.tree.map(lambda t_, p_: jnp.where(due, p_, t_), state["target"], params)
        metrics.update(loss=loss, grad_norm=norm)
        return ({"params": params, "target": target, "m": m, "v": v, "step": step,
                 "n_updates": n_updates}, metrics)

    return jax.jit(jax.vmap(one_run), donate_argnums=0)


def jax_state(st) -> dict:
    """The JAX training state of every run of the core ``st``, copied from its
    ``run_state_dict`` (before any update: Adam's moments at zero)."""
    runs = [st.run_state_dict(r) for r in range(st.n_runs)]
    if any(sd["n_updates"] for sd in runs):
        raise ValueError("copy the state before the first update (the moments start at zero)")

    def stacked(module: str) -> dict:
        return {k: jnp.asarray(np.stack([sd[module][k].numpy() for sd in runs]))
                for k in runs[0][module]}

    params = {"agents": stacked("agents"), "mixer": stacked("mixer")}
    target = {"agents": stacked("target_agents"), "mixer": stacked("target_mixer")}
    r = st.n_runs
    return {"params": params, "target": target,
            "m": jax.tree.map(jnp.zeros_like, params), "v": jax.tree.map(jnp.zeros_like, params),
            "step": jnp.zeros(r, jnp.int32), "n_updates": jnp.zeros(r, jnp.int32)}


def jax_batch(batches) -> dict:
    """The runs' ``TransitionBatch``-es as ``(R, B, ...)`` arrays (indices as int32)."""
    out = {}
    for f in ("state", "actions", "last_actions", "reward", "next_state", "terminated"):
        x = np.stack([getattr(b, f).numpy() for b in batches])
        out[f] = jnp.asarray(x.astype(np.int32) if x.dtype == np.int64 else x)
    return out


def _float64(batch):
    """A ``TransitionBatch`` with its float fields in float64 (``--float64``)."""
    return dataclasses.replace(batch, **{f: getattr(batch, f).double()
                                         for f in ("state", "reward", "next_state")})


# ---------------------------------------------------------------------------- the probe
def agreement(st, state, update, bufs, rngs, n: int, batch_size: int, *, f64: bool = False):
    """``n`` updates of the torch core ``st`` and of the JAX ``state`` on the same
    minibatches (their floats in float64 when ``f64``); returns (max |metric diff|, max
    |param diff|, max |param moved|, the JAX state, compile seconds (wall, CPU))."""
    before = {m: [st.run_state_dict(r)[m] for r in range(st.n_runs)] for m in _MODULES}
    dm, compile_s = 0.0, (0.0, 0.0)
    for i in range(n):
        batches = [b.sample(batch_size, g) for b, g in zip(bufs, rngs, strict=True)]
        if f64:
            batches = [_float64(b) for b in batches]
        ref = st.update(batches)
        w0, c0 = time.perf_counter(), time.process_time()
        state, metrics = update(state, jax_batch(batches))
        metrics = jax.device_get(metrics)
        if i == 0:
            compile_s = (time.perf_counter() - w0, time.process_time() - c0)
        for r, row in enumerate(ref):
            for k, v in row.items():
                dm = max(dm, abs(float(metrics[k][r]) - v))
    dp = moved = 0.0
    for module, side in (("agents", "params"), ("mixer", "params"),
                         ("target_agents", "target"), ("target_mixer", "target")):
        tree = jax.device_get(state[side][module.replace("target_", "")])
        for r in range(st.n_runs):
            sd = st.run_state_dict(r)[module]
            for k, v in sd.items():
                dp = max(dp, float(np.abs(tree[k][r] - v.numpy()).max()))
                moved = max(moved, float((v - before[module][r][k]).abs().max()))
    return dm, dp, moved, state, compile_s


def check_float64(name: str, n_runs: int, args: argparse.Namespace) -> tuple[float, float, float]:
    """:func:`agreement` with both sides in float64 (torch's default dtype and jax's x64):
    the ReLU/abs kinks that float32 rounding can flip on one side only (the module
    docstring) are then out of reach, so what is left is the arithmetic."""
    cfg = LearnerConfig(mixer=name)
    # the default dtype stays float64 through the updates too: the weights' constants
    # (torch.where(..., 1.0, alpha)) are made in it
    torch.set_default_dtype(torch.float64)
    try:
        st = make_stacked(n_agents=N_AGENTS, n_actions=N_ACTIONS, state_dim=STATE_DIM,
                          config=cfg, seeds=range(n_runs))
        rngs = [np.random.default_rng(r) for r in range(n_runs)]
        bufs = [_filled_buffer(g, STATE_DIM, N_ACTIONS) for g in rngs]
        dm, dp, moved, _, _ = agreement(st, jax_state(st), make_update(name, cfg), bufs, rngs,
                                        args.check_updates, args.batch_size, f64=True)
    finally:
        torch.set_default_dtype(torch.float32)
    return dm, dp, moved


def probe(name: str, n_runs: int, args: argparse.Namespace) -> dict:
    """One row of the table: the agreement check, then both sides timed in alternating
    blocks of CPU time (after 3 warm-up steps each)."""
    cfg = LearnerConfig(mixer=name)
    st = make_stacked(n_agents=N_AGENTS, n_actions=N_ACTIONS, state_dim=STATE_DIM, config=cfg,
                      seeds=range(n_runs))
    rngs = [np.random.default_rng(r) for r in range(n_runs)]
    bufs = [_filled_buffer(g, STATE_DIM, N_ACTIONS) for g in rngs]
    update = make_update(name, cfg)
    dm, dp, moved, state, compile_s = agreement(st, jax_state(st), update, bufs, rngs,
                                                args.check_updates, args.batch_size)
    n = args.batch_size
    holder = {"state": state}

    def torch_step() -> None:
        st.update([b.sample(n, g) for b, g in zip(bufs, rngs, strict=True)])

    def jax_step() -> None:
        batch = jax_batch([b.sample(n, g) for b, g in zip(bufs, rngs, strict=True)])
        holder["state"], metrics = update(holder["state"], batch)
        jax.device_get(metrics)

    sides = {"torch": torch_step, "jax": jax_step}
    for fn in sides.values():  # warm-up
        for _ in range(3):
            fn()
    cpu, done = dict.fromkeys(sides, 0.0), dict.fromkeys(sides, 0)
    wall = dict.fromkeys(sides, 0.0)
    block = args.seconds / args.blocks
    for _ in range(args.blocks):
        for key, fn in sides.items():
            w0, c0 = time.perf_counter(), time.process_time()
            while time.process_time() - c0 < block:
                fn()
                done[key] += 1
            cpu[key] += time.process_time() - c0
            wall[key] += time.perf_counter() - w0
    ups = {k: n_runs * done[k] / cpu[k] for k in sides}
    return {"mixer": name, "R": n_runs, "torch": ups["torch"], "jax": ups["jax"],
            "ratio": ups["jax"] / ups["torch"], "metric_diff": dm, "param_diff": dp,
            "param_moved": moved, "compile_wall_s": compile_s[0], "compile_cpu_s": compile_s[1],
            "cpu_s": cpu, "wall_s": wall,
            "ms_per_step": {k: 1e3 * cpu[k] / done[k] for k in sides}}


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mixers", default="cw_qmix,ow_qmix,vdn,qplex",
                    help=f"comma-separated, of {','.join(MIXERS)}")
    ap.add_argument("--runs", default="1,5", help="R values (stacked runs), comma-separated")
    ap.add_argument("--batch-size", type=int, default=128)
    ap.add_argument("--seconds", type=float, default=10.0,
                    help="CPU seconds per side per mixer per R (in --blocks alternating blocks)")
    ap.add_argument("--blocks", type=int, default=5)
    ap.add_argument("--check-updates", type=int, default=5,
                    help="updates of both sides on the same minibatches before comparing")
    ap.add_argument("--float64", action="store_true",
                    help="only the agreement check, both sides in float64 (no timing)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    for name in args.mixers.split(","):
        if name not in MIXERS:
            ap.error(f"mixer {name!r}: this probe implements {','.join(MIXERS)}")
    if args.float64:
        jax.config.update("jax_enable_x64", True)
        print(f"JAX probe, agreement in float64 after {args.check_updates} updates on the same "
              f"minibatches | torch {torch.__version__}, jax {jax.__version__}")
        print(f"{'mixer':8s} {'R':>2s} {'|d metric|':>10s} {'|d param|':>9s} {'moved':>8s}")
        out = []
        for name in args.mixers.split(","):
            for r in (int(x) for x in args.runs.split(",")):
                dm, dp, moved = check_float64(name, r, args)
                print(f"{name:8s} {r:2d} {dm:10.1e} {dp:9.1e} {moved:8.1e}", flush=True)
                out.append({"mixer": name, "R": r, "metric_diff": dm, "param_diff": dp,
                            "param_moved": moved})
        return out
    print(f"JAX probe | run-updates per CPU second, alternating blocks of "
          f"{args.seconds / args.blocks:.1f} s, {args.seconds:.0f} s per side | minibatch "
          f"{args.batch_size} | K={N_ACTIONS} S={STATE_DIM} N={N_AGENTS} | torch "
          f"{torch.__version__} ({torch.get_num_threads()} thread), jax {jax.__version__} "
          f"(XLA_FLAGS={os.environ.get('XLA_FLAGS')!r}) | "
          f"{platform.processor() or platform.machine()} | affinity "
          f"{sorted(os.sched_getaffinity(0))}", flush=True)
    print(f"{'mixer':8s} {'R':>2s} {'torch ups':>10s} {'jax ups':>9s} {'ratio':>6s} "
          f"{'torch ms/step':>13s} {'jax ms/step':>11s} {'|d metric|':>10s} {'|d param|':>9s} "
          f"{'moved':>8s} {'compile s':>9s}", flush=True)
    rows = []
    for name in args.mixers.split(","):
        for r in (int(x) for x in args.runs.split(",")):
            row = probe(name, r, args)
            ms = row["ms_per_step"]
            print(f"{name:8s} {r:2d} {row['torch']:10.1f} {row['jax']:9.1f} {row['ratio']:6.2f} "
                  f"{ms['torch']:13.2f} {ms['jax']:11.2f} {row['metric_diff']:10.1e} "
                  f"{row['param_diff']:9.1e} {row['param_moved']:8.1e} "
                  f"{row['compile_wall_s']:4.1f}/{row['compile_cpu_s']:4.1f}", flush=True)
            rows.append(row)
    print("ups: run-updates per CPU second (R runs x stacked steps / CPU s); ms/step: CPU ms "
          "per stacked step of R runs (sampling included); |d metric|, |d param|: largest "
          f"absolute difference after {args.check_updates} updates on the same minibatches; "
          "moved: the largest change of a parameter over those updates; compile: first JAX "
          "call, wall/CPU s")
    return rows


if __name__ == "__main__":
    main()
