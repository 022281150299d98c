"""The report's OPE section: pure functions, ``ope.csv`` and per-case metrics in.

* :func:`ope_table`: per department, FQE per step with its support and WIS per step with
  its ESS, next to the same policy's mean CR per step in the learned model and in the
  second environment (a synthetic case's true patient, or the population physiology);
* :func:`calibration_points` / :func:`calibration`: on synthetic data, each agent's OPE
  estimate against its true-patient CR per step, and per department and estimator the
  Spearman correlation over agents and the mean bias (estimate − truth); the learned model
  is scored the same way, so the report can say which column ranks the agents better;
* :func:`ope_sentences`: the reading's sentence.

The figure (:func:`vdmadrl.eval.figures.ope_calibration_figure`) only draws the points.
Per-step values are :func:`vdmadrl.eval.stats.cr_per_step` means over test cases, reward
per 30-s step in [0, 1].
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from vdmadrl.eval.ope.estimates import BEHAVIOUR_POLICY
from vdmadrl.eval.report import Table
from vdmadrl.eval.stats import spearman, with_cr_per_step
from vdmadrl.eval.tables import DASH, ENV_LABELS, display_name, format_number, present_envs

__all__ = ["CALIBRATION_ESTIMATES", "calibration", "calibration_caption", "calibration_points",
           "ope_sentences", "ope_table"]

CALIBRATION_ESTIMATES: tuple[tuple[str, str], ...] = (
    ("fqe", "FQE"), ("wis", "WIS"), ("learned", "learned model"))
"""The columns of :func:`calibration_points` scored against the truth, and their labels."""


def _second_env(case_metrics: pd.DataFrame) -> str | None:
    envs = [e for e in present_envs(case_metrics) if e != "learned"]
    return envs[0] if envs else None


def _rollout_per_step(case_metrics: pd.DataFrame) -> pd.DataFrame:
    """Mean CR per step per (department, policy) and env: columns ``learned``, ``true`` or
    ``population``, and ``recorded`` (the baseline's record)."""
    cm = with_cr_per_step(case_metrics)
    return cm.pivot_table(index=["department", "policy"], columns="env",
                          values="cr_per_step", aggfunc="mean")


def _order(rows: pd.DataFrame) -> pd.DataFrame:
    from vdmadrl.marl.registry import mixer_keys

    rank = {m: i for i, m in enumerate(mixer_keys())}
    key = [(p != BEHAVIOUR_POLICY, rank.get(x, 99), x, {"online": 0, "offline": 1}.get(o, 2),
            s, p) for p, x, o, s in zip(rows["policy"], rows["mixer"], rows["mode"],
                                         rows["seed"], strict=True)]
    return rows.iloc[sorted(range(len(rows)), key=key.__getitem__)]


def _labels(rows: pd.DataFrame) -> list[str]:
    info = rows.groupby("method", sort=False)[["mixer", "mode"]].first()
    n_seeds = rows.groupby("method")["seed"].nunique()
    out = []
    for m, s in zip(rows["method"], rows["seed"], strict=True):
        label = display_name(m, info, BEHAVIOUR_POLICY)
        out.append(f"{label}, seed {s}" if n_seeds[m] > 1 else label)
    return out


def _merged(ope: pd.DataFrame, case_metrics: pd.DataFrame) -> pd.DataFrame:
    """``ope`` with the rollouts' ``learned`` and ``second`` mean CR per step (for the
    baseline row: its recorded CR per step in both)."""
    ps = _rollout_per_step(case_metrics)
    second = _second_env(case_metrics)
    out = ope.copy()
    for col, env in (("learned", "learned"), ("second", second)):
        vals = []
        for dep, pol in zip(out["department"], out["policy"], strict=True):
            e = "recorded" if pol == BEHAVIOUR_POLICY else env
            vals.append(float(ps.at[(dep, pol), e]) if e in ps.columns and (dep, pol) in ps.index
                        else np.nan)
        out[col] = vals
    return out


def _num(x: float, spec: str = ".3f") -> str:
    return format_number(float(x), spec) if np.isfinite(x) else DASH


def ope_table(ope: pd.DataFrame, case_metrics: pd.DataFrame) -> list[Table]:
    """One table per department of ``ope`` (the frame of
    :func:`~vdmadrl.eval.ope.estimates.ope_estimates`): the baseline row (the recorded
    clinicians), then the agents in the mixer registry's order.

    Columns: FQE per step, its support and initial-state support; WIS per step, its ESS and
    the test cases that follow the policy to their end; the fraction of logged steps whose
    level is the policy's; the mean CR per step in the learned model and in the second
    environment of ``case_metrics``. ``numeric`` holds the numbers (and the CSV).
    """
    second = _second_env(case_metrics)
    second_label = ENV_LABELS.get(second, second) if second else "second environment"
    tables = []
    for dep in sorted(ope["department"].unique()):
        rows = _order(_merged(ope[ope["department"] == dep], case_metrics))
        index = pd.Index(_labels(rows), name="method")
        n_cases = int(rows["n_cases"].iloc[0])
        data = pd.DataFrame({
            "FQE / step": [_num(v) for v in rows["fqe_per_step"]],
            "FQE support": [_num(v, ".2f") for v in rows["fqe_support"]],
            "FQE init. support": [_num(v, ".2f") for v in rows["fqe_init_support"]],
            "WIS / step": [_num(v) for v in rows["wis_per_step"]],
            "WIS ESS": [_num(v, ".1f") for v in rows["wis_ess"]],
            "cases followed": [f"{int(k)} / {n_cases}" if np.isfinite(k) else DASH
                               for k in rows["wis_n_followed"]],  # NaN: not estimated
            "logged = policy": [_num(v, ".2f") for v in rows["policy_match"]],
            "CR / step, learned model": [_num(v) for v in rows["learned"]],
            f"CR / step, {second_label}": [_num(v) for v in rows["second"]],
        }, index=index)
        numeric = rows.set_index(index).rename(columns={"second": f"{second or 'second'}"})
        first = rows.iloc[0]
        caption = (
            f"{n_cases} test cases, {int(first['n_transitions'])} logged transitions. "
            f"Off-policy estimates from the records alone, per 30-s step (CR / steps, 0-1). "
            f"FQE ({first['fqe_method']}, each case for its own length): support is the "
            f"fraction of its Bellman queries whose leaf holds the policy's dose pair "
            f"(init. support: at the cases' first states); with low support the number is "
            f"borrowed from the doses that were given: do not read it alone. WIS: "
            f"per-decision weighted importance sampling with a behaviour model fitted on "
            f"the training cases (held-out log-loss {first['behaviour_log_loss']:.2f} nats; "
            f"uniform {first['behaviour_log_loss_uniform']:.2f}); ESS: the smallest "
            f"per-step effective sample size; {DASH} where no test case follows the policy "
            f"to its end. human (recorded): WIS is on-policy, so it equals the logged value; "
            f"FQE is its on-policy fit (its distance to the logged value is FQE's own "
            f"error); the rollout columns show its recorded CR per step.")
        tables.append(Table(name=f"ope_{dep}", title=f"Off-policy evaluation ({dep}): the "
                            f"logged test cases vs the rollouts", data=data,
                            numeric=numeric, caption=caption))
    return tables


def calibration_points(ope: pd.DataFrame, case_metrics: pd.DataFrame,
                       truth_env: str = "true") -> pd.DataFrame:
    """Per agent (rows of ``ope`` other than the baseline): ``department``, ``policy``,
    ``truth`` (mean CR per step on ``truth_env``) and the estimates ``fqe``, ``wis`` and
    ``learned`` (the learned model's mean CR per step). Empty without ``truth_env``."""
    cols = ["department", "policy", "truth", "fqe", "wis", "learned"]
    if truth_env not in set(case_metrics["env"]):
        return pd.DataFrame(columns=cols)
    ps = _rollout_per_step(case_metrics)
    rows = ope[ope["policy"] != BEHAVIOUR_POLICY]

    def look(dep: str, pol: str, env: str) -> float:
        ok = (dep, pol) in ps.index and env in ps.columns
        return float(ps.at[(dep, pol), env]) if ok else np.nan

    return pd.DataFrame({
        "department": rows["department"].to_numpy(), "policy": rows["policy"].to_numpy(),
        "truth": [look(d, p, truth_env) for d, p in zip(rows["department"], rows["policy"],
                                                       strict=True)],
        "fqe": rows["fqe_per_step"].to_numpy(np.float64),
        "wis": rows["wis_per_step"].to_numpy(np.float64),
        "learned": [look(d, p, "learned") for d, p in zip(rows["department"], rows["policy"],
                                                         strict=True)],
    }, columns=cols)


def calibration(points: pd.DataFrame,
                estimates: Sequence[str] = tuple(k for k, _ in CALIBRATION_ESTIMATES)
                ) -> pd.DataFrame:
    """Per department and estimate: ``n`` (agents with both numbers), ``spearman`` (rank
    correlation with the truth over agents; NaN below 3), ``bias`` (mean of estimate −
    truth) and ``mae`` (mean absolute error), per step."""
    out = []
    for dep, g in points.groupby("department", sort=True):
        for est in estimates:
            ok = np.isfinite(g[est].to_numpy(np.float64)) & np.isfinite(
                g["truth"].to_numpy(np.float64))
            err = (g[est] - g["truth"])[ok]
            out.append({"department": dep, "estimate": est, "n": int(ok.sum()),
                        "spearman": spearman(g, est, "truth").rho,
                        "bias": float(err.mean()) if ok.any() else np.nan,
                        "mae": float(err.abs().mean()) if ok.any() else np.nan})
    return pd.DataFrame(out, columns=["department", "estimate", "n", "spearman", "bias", "mae"])


def _scores(cal: pd.DataFrame, dep: str, n_agents: int) -> str:
    parts = []
    for est, label in CALIBRATION_ESTIMATES:
        r = cal[(cal["department"] == dep) & (cal["estimate"] == est)].iloc[0]
        if r["n"] == 0:
            parts.append(f"{label} defined for 0 of {n_agents}")
            continue
        of = f" ({r['n']} of {n_agents} defined)" if r["n"] < n_agents else ""
        rho = f"{r['spearman']:.2f}" if np.isfinite(r["spearman"]) else "undefined"
        parts.append(f"{label} Spearman {rho}, mean bias "
                     f"{r['bias']:+.3f}{of}")
    return "; ".join(parts)


def calibration_caption(cal: pd.DataFrame, points: pd.DataFrame) -> str:
    """The figure's caption: per department, Spearman and mean bias of each estimate."""
    deps = [f"{dep}: {_scores(cal, dep, int((points['department'] == dep).sum()))}"
            for dep in sorted(cal["department"].unique())]
    return ("Each trained agent's estimate against its mean CR per step on the true patients "
            "(the physiology that generated the synthetic records), identity line dashed; "
            "bias = estimate − truth, per step. " + ". ".join(deps) + ".")


def ope_sentences(ope: pd.DataFrame, case_metrics: pd.DataFrame) -> str:
    """The reading's sentence on OPE: with true patients, its calibration per department
    (Spearman and mean bias of FQE and WIS, and of the learned model for comparison);
    without, what the OPE column rests on and that it is uncalibrated here."""
    agents = ope[ope["policy"] != BEHAVIOUR_POLICY]
    points = calibration_points(ope, case_metrics)
    if len(points) and np.isfinite(points["truth"]).any():
        cal = calibration(points)
        per = [f"{dep}: {_scores(cal, dep, int((points['department'] == dep).sum()))}"
               for dep in sorted(cal["department"].unique())]
        return ("Off-policy estimates from the logged test cases against the true patients "
                "(per step, over the trained agents): " + "; ".join(per) + ".")
    per = []
    for dep, g in agents.groupby("department", sort=True):
        sup = g["fqe_support"].to_numpy(np.float64)
        sup = sup[np.isfinite(sup)] if np.isfinite(sup).any() else sup  # NaN: not estimated
        per.append(f"{dep}: FQE per step {_num(g['fqe_per_step'].min())} to "
                   f"{_num(g['fqe_per_step'].max())} over {len(g)} agents, median support "
                   f"{_num(float(np.median(sup)), '.2f')}, WIS defined for "
                   f"{int(np.isfinite(g['wis_per_step']).sum())}")
    return ("Off-policy estimates from the logged test cases (" + "; ".join(per) + "). "
            "Recorded cases carry no known physiology, so these estimates cannot be checked "
            "here; their calibration on a synthetic cohort (reproduce without --source) says "
            "how far to trust them.")
