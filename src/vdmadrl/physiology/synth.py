"""The synthetic VitalDB cohort on disk: ``cases.csv``, one ``.vital`` per case, the true patients.

:func:`synthesize` writes, for one department,

* ``DIR/cases.csv``: the clinical table in VitalDB's 74 columns (:mod:`.clinical_table`);
* ``DIR/<caseid>.vital``: the case's monitor and pump records (:mod:`.devices`), written by
  :func:`vdmadrl.data.vitalfile.write_vital` (``vitaldb.VitalFile`` reads them back exactly
  like the vitaldb package's own writer's output);
* ``DIR/trks.csv``: ``caseid, tname, tid`` of the tracks in each file, like VitalDB's
  ``/trks`` table (the local reader uses it instead of opening every file for its header);
* ``DIR/true_patients.parquet``: per case the true patient (PK/PD/haemodynamic parameters),
  the clinician's style, the timeline and the device plan: everything needed to simulate
  that patient again under any dosing (:func:`load_true_patients`);
* ``DIR/case_stats.csv``: per-case calibration statistics (:mod:`.calibration`);
* ``DIR/synth.json``: what was generated (seed, department, counts, settings) and the
  VitalDB attribution.

**A stopped cohort**: every file is written whole or not at all (:mod:`vdmadrl.io`), and a
mark, ``DIR/.synth-partial.json``, is written before the first of them and removed after
``synth.json``, the last. A run killed (or stopped by a full disk) while it writes leaves the
mark, so the folder stays recognisably this module's: the same command redoes the cohort
(its files are deleted first), and a reader of the folder refuses it as unfinished
(:func:`check_complete`) instead of reading half a cohort.

Calibration source: ``cohort_summary.json`` (aggregate statistics of VitalDB's adult TIVA
cases; Lee HC et al., VitalDB, a high-fidelity multi-parameter vital signs database in
surgical patients, Sci Data 2022;9:279, doi:10.1038/s41597-022-01411-5; CC BY-NC-SA 4.0).
Some cases are shorter than 1 h or longer than 8.3 h, as in VitalDB.

**Randomness**: the seed plan of :mod:`.batches`: one named stream per cohort-level draw
(patients, timelines, clinicians, clinical table, scenarios, device plans), one per case (its
device noise) and one per simulation batch. Batches group cases of similar length and
depend only on the cohort, so nothing depends on ``n_jobs``.

**Speed**: the closed-loop engine (:func:`vdmadrl.physiology.simulate.simulate_cases`)
costs about 1 ms of Python per 1-s step almost whatever the batch size, so large batches of
similar-length cases are what makes a 1,000-case cohort fast; ``write_vital`` is ~40x
faster than the vitaldb package's writer. ``benchmarks/synth.py`` measures both.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import hashlib
import json
import logging
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from vdmadrl.data.dataset import DEPARTMENTS
from vdmadrl.data.vitaldb import PARTIAL_MARK, check_complete
from vdmadrl.data.vitalfile import VITALDB_DTSTART
from vdmadrl.io import atomic_path, write_json, write_text
from vdmadrl.physiology.batches import (
    CHUNK_CASES,
    Batch,
    cohort_stream,
    make_batches,
    simulate_batch,
    write_batch,
    write_cases,
)
from vdmadrl.physiology.clinical_table import clinical_table
from vdmadrl.physiology.devices import (
    DEVICE,
    DeviceConfig,
    arterial_line_probabilities,
    sample_device_plan,
)
from vdmadrl.physiology.timeline import (
    anaesthesia_duration_sf,
    department_summary,
    load_cohort_summary,
    sample_timelines,
)
from vdmadrl.signals import TRACK_UNITS

__all__ = [
    "PRESETS",
    "SynthPreset",
    "SynthSummary",
    "build_cohort",
    "check_complete",
    "load_true_patients",
    "regenerate_tracks",
    "synthesize",
    "verify_cohort",
]

log = logging.getLogger(__name__)

# --------------------------------------------------------------------------------------
# Presets
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SynthPreset:
    """A synthetic cohort size.

    Attributes:
        n_cases: cases per department.
        caseend_range_s: recording length window ``(lo, hi)`` in s (VitalDB's distribution
            conditioned on it), ``None`` for VitalDB's full range.
    """

    n_cases: int
    caseend_range_s: tuple[float, float] | None = None


PRESETS: dict[str, SynthPreset] = {
    "smoke": SynthPreset(n_cases=12, caseend_range_s=(4500.0, 7200.0)),
    "quick": SynthPreset(n_cases=60),
    "paper": SynthPreset(n_cases=1000),
}
"""``smoke``: 12 short cases (75-120 min, each long enough for preprocessing's 1 h minimum)
for tests and ``make demo``; ``quick``: 60 cases of VitalDB's length mix; ``paper``: 1,000
(preprocessing keeps about 90 % of General and 95 % of Thoracic cases; `reproduce --preset
paper` sizes its cohorts per department instead, ``vdmadrl.config.PAPER_CASES``)."""


# --------------------------------------------------------------------------------------
# The cohort
# --------------------------------------------------------------------------------------


def build_cohort(
    department: str,
    n_cases: int,
    seed: int,
    *,
    summary: Mapping[str, Any] | None = None,
    caseend_range_s: tuple[float, float] | None = None,
    device: DeviceConfig = DEVICE,
    first_caseid: int = 1,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Everything about the cases except their signals: ``(clinical_table, true_patients)``.

    ``true_patients`` holds one row per case: ``caseid``; the true patient
    (:meth:`vdmadrl.physiology.patient.PatientCohort.to_frame`: covariates, ``asa``,
    ``department``, every PK/PD/haemodynamic parameter); the clinician's style
    (``clin_*``, :meth:`~vdmadrl.physiology.clinician.ClinicianStyle.to_frame`); the case's
    events (``scn_*``, :meth:`~vdmadrl.physiology.simulate.Scenario.to_frame`); the timeline
    (:data:`vdmadrl.physiology.timeline.TIMELINE_COLUMNS`); the device plan (``dev_*``,
    :func:`vdmadrl.physiology.devices.sample_device_plan`). Deterministic in ``seed``. Case
    ids run from ``first_caseid`` (a second cohort of the same population, e.g. extra
    evaluation patients, gets ids that cannot collide with the first one's).
    """
    if department not in DEPARTMENTS:
        raise ValueError(f"department must be one of {list(DEPARTMENTS)}, got {department!r}")
    if n_cases < 1:
        raise ValueError(f"n_cases must be >= 1, got {n_cases}")
    summary = load_cohort_summary() if summary is None else summary
    dep = department_summary(summary, department)
    if first_caseid < 1:
        raise ValueError(f"first_caseid must be >= 1, got {first_caseid}")
    caseids = np.arange(first_caseid, first_caseid + n_cases, dtype=np.int64)
    timelines = sample_timelines(summary, department, n_cases, cohort_stream(seed, "timelines"),
                                 caseend_range_s=caseend_range_s)
    engine = _engine_population(department, n_cases, summary, timelines, seed)
    anedur = timelines["aneend"] - timelines["anestart"]
    p0, p1 = arterial_line_probabilities(dep, anaesthesia_duration_sf(summary, department, 7200.0))
    p_line = np.where(anedur.to_numpy() >= 7200.0, p1, p0)
    aline = cohort_stream(seed, "aline").random(n_cases) < p_line
    plan = sample_device_plan(timelines, aline, cohort_stream(seed, "devices"), device)
    table = clinical_table(caseids, department, engine, timelines, aline, summary,
                           cohort_stream(seed, "table"))
    cohort = pd.concat(
        [pd.DataFrame({"caseid": caseids}), engine.reset_index(drop=True),
         timelines.reset_index(drop=True), plan.add_prefix("dev_")],
        axis=1,
    )
    return table, cohort


def _engine_population(
    department: str, n: int, summary: Mapping[str, Any], timelines: pd.DataFrame, seed: int
) -> pd.DataFrame:
    """True patients, clinician styles and scenarios: one frame, a row per case.

    Columns: :meth:`PatientCohort.to_frame` (covariates, ``asa``, ``department``, every
    parameter), :meth:`ClinicianStyle.to_frame` (``clin_*``) and :meth:`Scenario.to_frame`
    (``scn_*``): each part round-trips, so the case can be simulated again.
    """
    from vdmadrl.physiology.clinician import ClinicianStyle
    from vdmadrl.physiology.patient import sample_cohort
    from vdmadrl.physiology.simulate import Scenario

    patients = sample_cohort(summary, department, n, cohort_stream(seed, "patients"))
    style = ClinicianStyle.sample(n, cohort_stream(seed, "clinicians"))
    scenario = Scenario.sample(timelines, cohort_stream(seed, "scenarios"))
    return pd.concat([patients.to_frame(), style.to_frame(), scenario.to_frame()], axis=1)


# --------------------------------------------------------------------------------------
# The cohort on disk
# --------------------------------------------------------------------------------------


@dataclass
class SynthSummary:
    """What :func:`synthesize` wrote.

    Attributes:
        out_dir: the folder.
        department: "general" or "thoracic".
        n_cases: cases written.
        seed: the master seed.
        n_jobs: worker processes used.
        elapsed_s: wall time of the whole run.
        recording_h: total recording time of the cases (sum of ``caseend``), hours.
        n_records: records written, all tracks and cases.
        bytes_written: size of the ``.vital`` files.
        n_arterial_line: cases with an arterial line (``ART_MBP``).
        faults: injected device fault -> number of cases (preprocessing drops these).
    """

    out_dir: Path
    department: str
    n_cases: int
    seed: int
    n_jobs: int
    elapsed_s: float
    recording_h: float
    n_records: int
    bytes_written: int
    n_arterial_line: int
    faults: dict[str, int]

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["out_dir"] = str(self.out_dir)
        return d


def synthesize(
    out_dir: str | os.PathLike[str],
    department: str,
    n_cases: int,
    seed: int,
    *,
    progress: Callable[[int, int], None] | None = None,
    n_jobs: int | None = None,
    caseend_range_s: tuple[float, float] | None = None,
    summary: Mapping[str, Any] | None = None,
    device: DeviceConfig = DEVICE,
    chunk_cases: int = CHUNK_CASES,
    overwrite: bool = False,
    first_caseid: int = 1,
) -> SynthSummary:
    """Write a synthetic VitalDB cohort of one department to ``out_dir`` (module docstring).

    Args:
        out_dir: the folder (created; existing case files of the same ids are overwritten).
        department: "general" or "thoracic".
        n_cases: number of cases (case ids ``first_caseid`` .. ``first_caseid + n_cases - 1``).
        seed: master seed; the same seed writes a byte-identical ``cases.csv`` and the same
            records in every ``.vital``, whatever ``n_jobs``.
        progress: called as ``progress(cases_written, n_cases)``: with 0 when the work
            starts, then as each case's file is written (``n_jobs`` 1 or a single batch) or
            each batch a worker process finishes.
        n_jobs: worker processes (default ``os.cpu_count()``; 1 runs in this process).
        caseend_range_s: restrict recording lengths to ``(lo, hi)`` s (see :data:`PRESETS`).
        summary: the cohort summary (default: the packaged one).
        device: device realism settings.
        chunk_cases: at most this many cases per simulation batch (the records depend on
            the batches, which depend on this and the cohort, never on ``n_jobs``).
        overwrite: delete case files and tables already in ``out_dir`` even when no
            ``synth.json`` says this module wrote them. A cohort written by
            :func:`synthesize` (its ``synth.json`` says so, or the mark of a run stopped
            while writing it: module docstring) is always replaced (its case files, tables
            and temporary files are deleted first, so two cohorts never mix); anything else
            that looks like case data (``cases.csv``, ``<digits>.vital``; e.g. a local
            copy of VitalDB) is never deleted without ``overwrite``.
        first_caseid: the first case id (see :func:`build_cohort`).

    Raises:
        ValueError: an unknown department, ``n_cases < 1``, ``n_jobs < 1``.
        FileExistsError: ``out_dir`` holds case data not written by :func:`synthesize`
            and ``overwrite`` is false.

    Returns:
        A :class:`SynthSummary`; it is also written to ``out_dir/synth.json``.
    """
    t_start = time.perf_counter()
    if department not in DEPARTMENTS:
        raise ValueError(f"department must be one of {list(DEPARTMENTS)}, got {department!r}")
    if n_cases < 1:
        raise ValueError(f"n_cases must be >= 1, got {n_cases}")
    n_jobs = (os.cpu_count() or 1) if n_jobs is None else int(n_jobs)
    if n_jobs < 1:
        raise ValueError(f"n_jobs must be >= 1, got {n_jobs}")
    if chunk_cases < 1:
        raise ValueError(f"chunk_cases must be >= 1, got {chunk_cases}")
    out = Path(out_dir)
    _prepare_folder(out, overwrite)
    write_json(out / PARTIAL_MARK, {"generator": _GENERATOR, "department": department,
                                    "n_cases": int(n_cases), "seed": int(seed)})
    if progress:
        progress(0, n_cases)
    table, cohort = build_cohort(department, n_cases, seed, summary=summary,
                                 caseend_range_s=caseend_range_s, device=device,
                                 first_caseid=first_caseid)
    with atomic_path(out / "cases.csv") as tmp:
        table.to_csv(tmp, index=False)
    with atomic_path(out / "true_patients.parquet") as tmp:
        cohort.to_parquet(tmp, index=False)

    batches = make_batches(out, int(seed), cohort, device, chunk_cases)
    # longest batches first, so the last worker does not start a long batch alone
    batches.sort(key=lambda b: -len(b.caseids) * float(b.cohort["caseend"].max()))
    workers = min(n_jobs, len(batches))
    results = _write_cases(batches, workers, n_cases, progress)
    _write_case_tables(out, results)
    faults = cohort["dev_fault"].value_counts()
    summary_out = SynthSummary(
        out_dir=out, department=department, n_cases=n_cases, seed=int(seed), n_jobs=workers,
        elapsed_s=time.perf_counter() - t_start,
        recording_h=float(cohort["caseend"].sum() / 3600.0),
        n_records=int(sum(r["n_records"] for r in results)),
        bytes_written=int(sum(r["bytes"] for r in results)),
        n_arterial_line=int(cohort["dev_aline"].sum()),
        faults={str(k): int(v) for k, v in faults.items() if k},
    )
    _write_synth_json(out, summary_out, device, chunk_cases, caseend_range_s)
    (out / PARTIAL_MARK).unlink()  # the cohort is whole
    log.info("synthesized %d %s cases (%.0f recording hours) in %.1f s with %d workers",
             n_cases, department, summary_out.recording_h, summary_out.elapsed_s, workers)
    return summary_out


def _write_synth_json(out: Path, summary: SynthSummary, device: DeviceConfig, chunk_cases: int,
                      caseend_range_s: tuple[float, float] | None) -> None:
    """``synth.json``: the summary, what makes the run reproducible, the attribution."""
    meta = {
        **summary.to_dict(),
        "generator": _GENERATOR,
        "files": {"cases.csv": "clinical table (VitalDB's 74 columns)",
                  "<caseid>.vital": "monitor and pump records",
                  "trks.csv": "caseid, tname, tid of every track",
                  "true_patients.parquet": "true patient, clinician, timeline, device plan",
                  "case_stats.csv": "per-case statistics of the records (cohort_report)"},
        "device_config": dataclasses.asdict(device),
        "chunk_cases": int(chunk_cases),
        "caseend_range_s": list(caseend_range_s) if caseend_range_s else None,
        "attribution": _ATTRIBUTION,
    }
    write_text(out / "synth.json", json.dumps(meta, indent=1, sort_keys=True) + "\n")


def _write_cases(batches: list[Batch], workers: int, n_cases: int,
                 progress: Callable[[int, int], None] | None) -> list[dict[str, Any]]:
    """Simulate and write every batch, in this process or a pool; results sorted by case id.

    ``progress(cases_written, n_cases)`` after each case here, after each batch from a pool.
    """
    results: list[dict[str, Any]] = []
    if workers <= 1:
        for b in batches:
            for res in write_cases(b):
                results.append(res)
                if progress:
                    progress(len(results), n_cases)
    else:
        with cf.ProcessPoolExecutor(max_workers=workers) as pool:
            futures = [pool.submit(write_batch, b) for b in batches]
            for fut in cf.as_completed(futures):
                results.extend(fut.result())
                if progress:
                    progress(len(results), n_cases)
    results.sort(key=lambda r: r["caseid"])
    return results


def _write_case_tables(out: Path, results: list[dict[str, Any]]) -> None:
    """``trks.csv`` (the tracks of each file) and ``case_stats.csv`` (per-case statistics)."""
    trks = pd.DataFrame(
        [(r["caseid"], name, _tid(r["caseid"], name)) for r in results for name in r["tracks"]],
        columns=["caseid", "tname", "tid"])
    with atomic_path(out / "trks.csv") as tmp:
        trks.to_csv(tmp, index=False)
    stats = pd.DataFrame([{"caseid": r["caseid"], **r["stats"]} for r in results])
    with atomic_path(out / "case_stats.csv") as tmp:
        stats.to_csv(tmp, index=False)


_GENERATOR = "vdmadrl.physiology.synth"
_OUTPUT_FILES = ("cases.csv", "trks.csv", "true_patients.parquet", "synth.json", "case_stats.csv")
def _ours(out: Path) -> bool:
    """Whether ``out`` holds a cohort of this module, whole (its ``synth.json`` says so) or
    stopped while it was written (the mark :data:`PARTIAL_MARK` is there)."""
    for name in ("synth.json", PARTIAL_MARK):
        try:
            meta = json.loads((out / name).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if isinstance(meta, dict) and meta.get("generator") == _GENERATOR:
            return True
    return False


def _is_temporary(p: Path) -> bool:
    """A temporary file that :func:`vdmadrl.io.atomic_path` left (a run killed mid-write)."""
    return p.name.startswith(".") and ".tmp" in p.name and p.is_file()


def _prepare_folder(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    old = [p for p in out.iterdir()
           if p.name in _OUTPUT_FILES or (p.suffix == ".vital" and p.stem.isdigit())]
    ours = _ours(out)
    if old and not (ours or overwrite):
        raise FileExistsError(
            f"{out} holds case data that synthesize() did not write ({len(old)} files such as "
            f"{old[0].name}); choose another folder, or replace them with `vdmadrl data synth "
            f"--overwrite` (Python: overwrite=True)")
    if ours:  # the temporary files of a run killed mid-write go too
        old += [p for p in out.iterdir() if _is_temporary(p)]
    if old:
        log.info("replacing the %d cohort files in %s", len(old), out)
    for p in old:
        p.unlink()


_ATTRIBUTION = (
    "Synthetic data calibrated on aggregate statistics of VitalDB: Lee HC, Park Y, Yoon SB, "
    "Yang SM, Park D, Jung CW. VitalDB, a high-fidelity multi-parameter vital signs database "
    "in surgical patients. Sci Data 2022;9:279. doi:10.1038/s41597-022-01411-5. The VitalDB "
    "dataset is released under CC BY-NC-SA 4.0 with the VitalDB data use agreement; the "
    "derived summary used here carries the same licence and attribution."
)


def _tid(caseid: int, tname: str) -> str:
    """A stable 40-hex track id, like VitalDB's ``/trks`` ``tid`` column."""
    return hashlib.sha1(f"vdmadrl-synth/{caseid}/{tname}".encode()).hexdigest()


# --------------------------------------------------------------------------------------
# Regenerate and verify
# --------------------------------------------------------------------------------------


def load_true_patients(out_dir: str | os.PathLike[str]) -> pd.DataFrame:
    """Read ``DIR/true_patients.parquet`` (one row per case; see :func:`build_cohort`)."""
    path = Path(out_dir) / "true_patients.parquet"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist; is {out_dir} a folder written by synthesize()?")
    return pd.read_parquet(path)


def _saved_run(out_dir: Path) -> tuple[int, pd.DataFrame, DeviceConfig, int]:
    meta_path = out_dir / "synth.json"
    check_complete(out_dir)
    if not meta_path.exists():
        raise FileNotFoundError(f"{meta_path} does not exist; is {out_dir} a folder written by synthesize()?")
    meta = json.loads(meta_path.read_text(encoding="utf-8"))
    cfg = {k: tuple(v) if isinstance(v, list) else v for k, v in meta["device_config"].items()}
    return (int(meta["seed"]), load_true_patients(out_dir), DeviceConfig(**cfg),
            int(meta["chunk_cases"]))


def regenerate_tracks(
    out_dir: str | os.PathLike[str], caseids: Sequence[int]
) -> dict[int, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Re-simulate cases of a written cohort: ``caseid -> tracks`` exactly as written.

    Uses ``synth.json`` (seed, device settings) and ``true_patients.parquet``; re-runs the
    simulation batches that hold the requested cases.
    """
    out = Path(out_dir)
    seed, cohort, device, max_cases = _saved_run(out)
    want = {int(c) for c in caseids}
    unknown = want - set(cohort["caseid"].astype(int))
    if unknown:
        raise ValueError(f"cases {sorted(unknown)[:5]} are not in {out}/true_patients.parquet")
    res: dict[int, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
    for b in make_batches(out, seed, cohort, device, max_cases):
        if want.isdisjoint(b.caseids):
            continue
        for cid, (tracks, _sig) in zip(b.caseids, simulate_batch(b), strict=True):
            if cid in want:
                res[cid] = tracks
    return res


def _verify_batch(args: tuple[str, list[int]]) -> list[str]:
    import vitaldb

    out_dir, caseids = args
    problems = []
    for cid, tracks in regenerate_tracks(out_dir, caseids).items():
        vf = vitaldb.VitalFile(str(Path(out_dir) / f"{cid}.vital"))
        if set(vf.trks) != set(tracks):
            problems.append(f"case {cid}: tracks {sorted(set(vf.trks) ^ set(tracks))} differ")
            continue
        for name, (t, v) in tracks.items():
            order = np.argsort(t, kind="stable")
            recs = vf.trks[name].recs
            got_t = np.fromiter((r["dt"] for r in recs), np.float64, len(recs))
            got_v = np.fromiter((r["val"] for r in recs), np.float64, len(recs))
            want_t = VITALDB_DTSTART + np.asarray(t, np.float64)[order]
            want_v = np.asarray(v, np.float64)[order].astype(np.float32).astype(np.float64)
            if not (np.array_equal(got_t, want_t) and np.array_equal(got_v, want_v)):
                problems.append(f"case {cid}: {name} records differ")
            if vf.trks[name].unit != TRACK_UNITS[name]:
                problems.append(f"case {cid}: {name} unit {vf.trks[name].unit!r}")
    return problems


def verify_cohort(
    out_dir: str | os.PathLike[str], caseids: Sequence[int] | None = None, *, n_jobs: int | None = None
) -> int:
    """Check that ``vitaldb.VitalFile`` reads every ``.vital`` back as the records generated.

    Each case is re-simulated (:func:`regenerate_tracks`) and the package's reader output is
    compared record by record: times ``dtstart + t_s`` (float64) in stable time order, values
    as float32, and units. Returns the number of cases checked.

    Raises:
        AssertionError: naming the first few cases and tracks that differ.
    """
    out = Path(out_dir)
    seed, cohort, device, max_cases = _saved_run(out)
    ids = [int(c) for c in (cohort["caseid"] if caseids is None else caseids)]
    want = set(ids)
    jobs = [(str(out), [c for c in b.caseids if c in want])
            for b in make_batches(out, seed, cohort, device, max_cases)]
    jobs = [j for j in jobs if j[1]]
    n_jobs = min((os.cpu_count() or 1) if n_jobs is None else n_jobs, len(jobs)) or 1
    if n_jobs <= 1:
        problems = [p for j in jobs for p in _verify_batch(j)]
    else:
        with cf.ProcessPoolExecutor(max_workers=n_jobs) as pool:
            problems = [p for res in pool.map(_verify_batch, jobs) for p in res]
    if problems:
        raise AssertionError(f"{len(problems)} mismatches, e.g. " + "; ".join(problems[:5]))
    return len(ids)
