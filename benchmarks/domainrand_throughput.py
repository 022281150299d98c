"""Env steps/s of the training sources: the learned model vs the physiology engine.

In ONE run on the SAME small toy cohort (:func:`vdmadrl.sim.toy.toy_dataset`), B = 16 cases
per round, uniformly random dose levels, whole rounds (reset included, which for the
physiology draws 16 new virtual patients and scenarios), measures the env steps (patient
steps of active slots) per second of

* ``model``: the simulator's forest (``--trees``, the quick preset's 50 by default) with the
  pump's nominal CP/CE (:meth:`vdmadrl.sim.simulator.Simulator.dynamics`);
* ``physiology``: :class:`vdmadrl.sim.randomized.RandomizedPatientDynamics`;
* ``physiology, staggered t0``: the same with every case's first record at its own time
  (0-300 s, as in real data); the virtual patients run on the episode's clock, so this
  should cost the same (one batched simulator, not one per start time).

Single-threaded (BLAS/OpenMP/numba threads 1); wall-clock and, in parentheses, CPU-time rates.

    .venv/bin/python benchmarks/domainrand_throughput.py
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def _rate(env, ids: np.ndarray, rounds: int, seed: int) -> tuple[float, float]:
    """(env steps/s wall, CPU) over ``rounds`` whole rounds of B cases with random levels."""
    rng = np.random.default_rng(seed)
    b = env.batch_size
    steps = 0
    w0, c0 = time.perf_counter(), time.process_time()
    for r in range(rounds):
        env.reset(ids[(r * b + np.arange(b)) % len(ids)], seed=int(rng.integers(2**31)))
        while not env.done:
            active = env.active.sum()
            env.step(rng.integers(0, env.n_actions, (b, env.n_agents)))
            steps += int(active)
    w, c = time.perf_counter() - w0, time.process_time() - c0
    return steps / w, steps / max(c, 1e-9)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", type=int, default=40)
    ap.add_argument("--steps", default="120,240", help="lo,hi case length in 30-s steps")
    ap.add_argument("--trees", type=int, default=50)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    from vdmadrl.sim.env import BatchedAnesthesiaEnv, CaseTable
    from vdmadrl.sim.features import make_pairs
    from vdmadrl.sim.forest import RandomForestPatientModel
    from vdmadrl.sim.randomized import RandomizedPatientDynamics
    from vdmadrl.sim.simulator import Simulator
    from vdmadrl.sim.spaces import fit_action_levels, fit_state_encoder
    from vdmadrl.sim.toy import toy_dataset

    lo, hi = (int(x) for x in args.steps.split(","))
    df = toy_dataset(args.cases, (lo, hi), seed=args.seed)
    train = df[df["split"] == "train"]
    pairs = make_pairs(train)
    model = RandomForestPatientModel(n_estimators=args.trees, random_state=0).fit(pairs.X, pairs.Y)
    sim = Simulator(model, fit_state_encoder(train), fit_action_levels(train, 5),
                    info={"concentrations": "nominal"})
    cases = CaseTable.from_dataset(train)
    shift = np.random.default_rng(1).integers(0, 11, len(cases)) * 30.0
    staggered = CaseTable(cases.caseid, cases.initial_state, cases.n_steps, cases.department,
                          cases.t0_s + shift)
    ids = cases.caseid
    print(f"{len(ids)} training cases of {lo}-{hi} steps, B = {args.batch}, {args.trees} trees, "
          f"{args.rounds} rounds each")
    envs = {
        "model": BatchedAnesthesiaEnv(sim.dynamics(), cases, sim.encoder, sim.levels,
                                      batch_size=args.batch),
        "physiology": BatchedAnesthesiaEnv(RandomizedPatientDynamics(cases, seed=0), cases,
                                           sim.encoder, sim.levels, batch_size=args.batch),
        "physiology, staggered t0": BatchedAnesthesiaEnv(
            RandomizedPatientDynamics(staggered, seed=0), staggered, sim.encoder, sim.levels,
            batch_size=args.batch),
    }
    rates = {}
    for name, env in envs.items():
        _rate(env, ids, 1, args.seed)  # warm-up (numba compile, caches)
        rates[name] = _rate(env, ids, args.rounds, args.seed)
        print(f"{name:>26}: {rates[name][0]:9,.0f} env steps/s ({rates[name][1]:,.0f} CPU)")
    base = rates["model"][0]
    for name in list(rates)[1:]:
        print(f"{name} / model: {rates[name][0] / base:.2f}x")


if __name__ == "__main__":
    main()
