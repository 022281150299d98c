"""The clinical table (``cases.csv``) of the synthetic cohort, in VitalDB's 74 columns.

:func:`clinical_table` fills, in VitalDB's order and units (times in s from casestart, age in
years, height cm, weight kg, BMI kg/m2), ``caseid, subjectid, casestart, caseend, anestart,
aneend, opstart, opend, age, sex, height, weight, bmi, asa, department, optype, approach,
position, ane_type, aline1``; the other columns are empty (NaN): they are not calibrated and
nothing downstream reads them.

Calibration: ``cohort_summary.json`` (ASA and optype counts of VitalDB's adult TIVA cases;
Lee HC et al., Sci Data 2022;9:279, doi:10.1038/s41597-022-01411-5; CC BY-NC-SA 4.0) and
``docs/references.md`` §V2 for the approach and position mix.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd

from vdmadrl.data.dataset import DEPARTMENTS
from vdmadrl.physiology.timeline import department_summary

__all__ = ["CLINICAL_COLUMNS_74", "clinical_table"]

CLINICAL_COLUMNS_74: tuple[str, ...] = (
    "caseid", "subjectid", "casestart", "caseend", "anestart", "aneend", "opstart", "opend",
    "adm", "dis", "icu_days", "death_inhosp", "age", "sex", "height", "weight", "bmi", "asa",
    "emop", "department", "optype", "dx", "opname", "approach", "position", "ane_type",
    "preop_htn", "preop_dm", "preop_ecg", "preop_pft", "preop_hb", "preop_plt", "preop_pt",
    "preop_aptt", "preop_na", "preop_k", "preop_gluc", "preop_alb", "preop_ast", "preop_alt",
    "preop_bun", "preop_cr", "preop_ph", "preop_hco3", "preop_be", "preop_pao2",
    "preop_paco2", "preop_sao2", "cormack", "airway", "tubesize", "dltubesize", "lmasize",
    "iv1", "iv2", "aline1", "aline2", "cline1", "cline2", "intraop_ebl", "intraop_uo",
    "intraop_rbc", "intraop_ffp", "intraop_crystalloid", "intraop_colloid", "intraop_ppf",
    "intraop_mdz", "intraop_ftn", "intraop_rocu", "intraop_vecu", "intraop_eph",
    "intraop_phe", "intraop_epi", "intraop_ca",
)
"""The 74 columns of VitalDB's clinical information table, in the API's order."""

# docs/references.md §V2 (TIVA candidate cohort, n = 1,972 General / 582 Thoracic). Only the listed
# categories are sampled (renormalised): the reference gives no counts for the rest.
_APPROACH_COUNTS = {
    "general": {"Open": 1344, "Videoscopic": 610, "Robotic": 18},
    "thoracic": {"Videoscopic": 495, "Open": 73, "Robotic": 14},
}
_POSITION_COUNTS = {
    "general": {"Supine": 1457, "Lithotomy": 335},
    "thoracic": {"Left lateral decubitus": 302, "Right lateral decubitus": 209, "Supine": 59},
}
_ALINE_SITES = {"Right radial": 0.85, "Left radial": 0.15}  # assumption: radial, mostly right


def _categorical(rng: np.random.Generator, counts: Mapping[str, float], n: int) -> np.ndarray:
    names = list(counts)
    p = np.asarray([float(counts[k]) for k in names])
    return np.asarray(names, dtype=object)[rng.choice(len(names), size=n, p=p / p.sum())]


def clinical_table(
    caseids: np.ndarray,
    department: str,
    covariates: pd.DataFrame,
    timelines: pd.DataFrame,
    aline: np.ndarray,
    summary: Mapping[str, Any],
    rng: np.random.Generator,
) -> pd.DataFrame:
    """The 74-column clinical table (:data:`CLINICAL_COLUMNS_74`) of the synthetic cases.

    Args:
        caseids: ``(n,)`` case ids.
        department: "general" or "thoracic".
        covariates: ``age`` (yr), ``sex`` (1 = M, 0 = F, or "M"/"F"), ``height`` (cm),
            ``weight`` (kg), optionally ``asa``; ``n`` rows.
        timelines: :func:`vdmadrl.physiology.timeline.sample_timelines`' frame.
        aline: ``(n,)`` bool, the case has an arterial line (``aline1`` is then a site, else
            NaN).
        summary: the cohort summary (``asa_counts`` when ``covariates`` has no ``asa``,
            ``optype_counts``).
        rng: generator for the categorical columns.
    """
    n = len(caseids)
    if not (len(covariates) == len(timelines) == len(aline) == n):
        raise ValueError("caseids, covariates, timelines and aline must have one row per case")
    dep = department_summary(summary, department)
    key = department if department in DEPARTMENTS else {v: k for k, v in DEPARTMENTS.items()}[department]
    sex = covariates["sex"].to_numpy()
    if sex.dtype.kind in "fiub":
        sex = np.where(sex.astype(float) >= 0.5, "M", "F")
    height = covariates["height"].to_numpy(float)
    weight = covariates["weight"].to_numpy(float)
    if "asa" in covariates:
        asa = covariates["asa"].to_numpy(float)
    else:
        asa = _categorical(rng, dep["asa_counts"], n).astype(float)
    table = pd.DataFrame(np.nan, index=pd.RangeIndex(n), columns=list(CLINICAL_COLUMNS_74), dtype=object)
    table = table.astype({c: "float64" for c in CLINICAL_COLUMNS_74})
    out: dict[str, Any] = {
        "caseid": np.asarray(caseids, dtype=np.int64),
        "subjectid": rng.permutation(np.arange(1, 20 * n + 1))[:n].astype(np.int64) if n else np.zeros(0, np.int64),
        **{c: timelines[c].to_numpy(float).round().astype(np.int64)
           for c in ("casestart", "caseend", "anestart", "aneend", "opstart", "opend")},
        "age": np.round(covariates["age"].to_numpy(float)),
        "sex": np.asarray(sex, dtype=object),
        "height": np.round(height, 1),
        "weight": np.round(weight, 1),
        "bmi": np.round(weight / (height / 100.0) ** 2, 1),
        "asa": asa,
        "department": np.full(n, DEPARTMENTS[key], dtype=object),
        "optype": _categorical(rng, dep["optype_counts"], n),
        "approach": _categorical(rng, _APPROACH_COUNTS[key], n),
        "position": _categorical(rng, _POSITION_COUNTS[key], n),
        "ane_type": np.full(n, "General", dtype=object),
    }
    site = _categorical(rng, _ALINE_SITES, n)
    out["aline1"] = np.where(np.asarray(aline, dtype=bool), site, None)
    for k, v in out.items():
        table[k] = v
    for k in ("sex", "department", "optype", "approach", "position", "ane_type", "aline1"):
        table[k] = table[k].astype(object)
    return table
