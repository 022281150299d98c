"""Evaluation on the true patients: one batched simulator vs one simulator per start time.

The evaluation runs every policy on each test case's true patient. Cases start at different
times (their first record, s from casestart), and the true-patient simulator and the
synthetic clinician used to run one clock each, so the evaluation built one simulator (and
one clinician) per distinct start time: in a synthetic cohort, one per case. Now one
simulator steps the whole batch with a clock per patient
(:class:`~vdmadrl.sim.dynamics.TruePatientDynamics`, :class:`~vdmadrl.eval.policies.ClinicianAdapter`).

Both sides run here on the same ``--cases`` synthetic cases (real true patients and clinician
styles from :func:`vdmadrl.physiology.synth.build_cohort`, each case starting at its own
time, 2 h each) with the clinician and the PID:

* batched: :func:`vdmadrl.eval.rollout.rollout` with all cases in one batch;
* per start time (the obvious way, and the old cost): the same call with ``batch_size=1``,
  one simulator and one clinician per case.

Figures are case-hours per second (wall clock; process CPU in brackets). Single-threaded.

    .venv/bin/python benchmarks/evaluation.py --cases 100
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from vdmadrl.eval.policies import ClinicianAdapter, PIDConfig, PIDPolicy  # noqa: E402
from vdmadrl.eval.rollout import rollout  # noqa: E402
from vdmadrl.physiology.synth import build_cohort  # noqa: E402
from vdmadrl.signals import STATE  # noqa: E402
from vdmadrl.sim.dynamics import TruePatientDynamics  # noqa: E402
from vdmadrl.sim.env import BatchedAnesthesiaEnv, CaseTable  # noqa: E402
from vdmadrl.sim.spaces import ActionLevels, StateEncoder  # noqa: E402


def _env(tp, hours: float) -> BatchedAnesthesiaEnv:
    n = len(tp)
    init = np.zeros((n, len(STATE)))
    init[:, :4] = tp[["age", "sex", "weight", "height"]].to_numpy()
    # each case starts a minute before its own induction, as a record would
    cases = CaseTable(caseid=tp["caseid"].to_numpy(np.int64), initial_state=init,
                      n_steps=np.full(n, int(hours * 120)), department=np.full(n, "general"),
                      t0_s=np.maximum(tp["induction"].to_numpy(np.float64) - 60.0, 0.0))
    enc = StateEncoder("minmax", offset=np.zeros(len(STATE)), scale=np.ones(len(STATE)))
    levels = ActionLevels(np.array([[0.0, 0.5, 1.0, 2.0, 4.0], [0.0, 0.1, 0.2, 0.4, 0.8]]))
    return BatchedAnesthesiaEnv(TruePatientDynamics.from_true_patients(tp), cases, enc, levels,
                                batch_size=1)


def _time(fn) -> tuple[float, float, object]:
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - w, time.process_time() - c, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=100)
    ap.add_argument("--hours", type=float, default=2.0)
    args = ap.parse_args()
    _, tp = build_cohort("general", args.cases, seed=0)
    env = _env(tp, args.hours)
    ids = env.cases.caseid
    print(f"evaluation on true patients | {args.cases} cases x {args.hours:g} h, "
          f"{len(np.unique(env.cases.t0_s))} distinct start times")
    rollout(PIDPolicy(PIDConfig()), env, ids[:2], env_name="true")  # warm-up (numba, imports)
    case_h = args.cases * args.hours
    print(f"{'policy':<10} {'batched case-h/s':>20} {'per start time':>20} {'ratio':>7}")
    for name, pol in (("clinician", ClinicianAdapter.from_true_patients(tp)),
                      ("pid", PIDPolicy(PIDConfig()))):
        wb, cb, fb = _time(lambda p=pol: rollout(p, env, ids, env_name="true", batch_size=256))
        wn, cn, fn = _time(lambda p=pol: rollout(p, env, ids, env_name="true", batch_size=1))
        assert len(fb) == len(fn)
        print(f"{name:<10} {case_h / wb:>9.0f} ({case_h / cb:>7.0f}) {case_h / wn:>9.0f} "
              f"({case_h / cn:>7.0f}) {wn / wb:>6.1f}x")


if __name__ == "__main__":
    main()
