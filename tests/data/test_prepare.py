"""`data prepare` end to end on small hand-made .vital files, one per defect.

The files are written with the vitaldb package's own writer (``vitaldb.VitalFile``, with
``vf.dtend`` set by hand, since ``add_track`` does not update it) and damaged with
:func:`vdmadrl.data.fixtures.damage_file`. Each case's fate in the report is asserted: one
case per kind of bad input (corrupt, truncated, empty and foreign files; missing and
out-of-unit tracks; backward and duplicate timestamps; syringe resets; missing
demographics), each with its true reason.
"""

import dataclasses
import json
import os

import numpy as np
import pytest

from vdmadrl.data.cohort import CohortConfig
from vdmadrl.data.dataset import load_dataset
from vdmadrl.data.fixtures import (
    FixtureCase,
    clinical_row,
    damage_file,
    make_case_records,
    write_clinical_table,
    write_vital,
)
from vdmadrl.data.prepare import PrepareConfig, prepare_dataset, write_report
from vdmadrl.data.vitalfile import write_vital as fast_write_vital

D = 4500.0  # 75 min: about 148 steps, above the 120-step minimum

# caseid -> (fixture, expected (stage, substring of the reason))
CASES = {
    1: (FixtureCase(1, duration_s=D), ("kept", "")),
    2: (FixtureCase(2, duration_s=D, device_offsets_s={"Solar8000": 80.0}), ("kept", "")),
    3: (FixtureCase(3, duration_s=D, device_offsets_s={"Solar8000": 150.0}), ("align", "after BIS")),
    4: (FixtureCase(4, duration_s=D, syringe_reset_s=(1500.0, 3000.0)), ("kept", "")),
    5: (FixtureCase(5, duration_s=D, bis_on_s=200.0), ("kept", "")),
    6: (FixtureCase(6, duration_s=D, gap=("BIS/BIS", 2000.0, 600.0)), ("gaps", "BIS/BIS: gap of 9.5 min")),
    7: (FixtureCase(7, duration_s=D, gap=("Solar8000/HR", 2000.0, 60.0)), ("kept", "")),
    8: (FixtureCase(8, duration_s=D, duplicates=True), ("kept", "")),
    9: (FixtureCase(9, duration_s=D, missing=("Solar8000/BT",)), ("cohort", "missing Solar8000/BT")),
    10: (FixtureCase(10, duration_s=D), ("read", "truncated file: 10.vital is truncated")),  # cut in half
    11: (None, ("read", "11.vital: not a .vital file (not gzip-compressed)")),  # random bytes
    12: (FixtureCase(12, duration_s=3000.0), ("filter", "too short")),
    13: (FixtureCase(13, duration_s=30600.0), ("filter", "too long")),
    14: (FixtureCase(14, duration_s=D), ("values", "Solar8000/BT: all")),  # BT in Fahrenheit
    15: (FixtureCase(15, duration_s=D), ("kept", "")),  # HR artefact spikes
    16: (FixtureCase(16, duration_s=D), ("demographics", "no row in the clinical table")),
    17: (FixtureCase(17, duration_s=D), ("demographics", "weight is missing")),
    18: (FixtureCase(18, duration_s=D, nibp=True), ("kept", "")),
    19: (FixtureCase(19, duration_s=D), ("cohort", "department is 'Thoracic surgery'")),
    20: (FixtureCase(20, duration_s=D), ("cohort", "age >= 18: age is 16")),
    21: (FixtureCase(21, duration_s=D), ("cohort", "ane_type is 'Spinal'")),
    22: (FixtureCase(22, duration_s=7200.0, end_s={"Solar8000/BT": 5000.0}), ("kept", "")),
    # files cut to 99%, 99.5% and 97% of their bytes (the last track loses its end)
    23: (FixtureCase(23, duration_s=D), ("read", "truncated file: 23.vital is truncated")),
    24: (FixtureCase(24, duration_s=D), ("read", "truncated file: 24.vital is truncated")),
    25: (FixtureCase(25, duration_s=D), ("read", "truncated file: 25.vital is truncated")),
    26: (FixtureCase(26, duration_s=D), ("read", "26.vital: empty file (0 bytes)")),
    27: (FixtureCase(27, duration_s=D), ("read", "27.vital: not a .vital file (no VITA signature)")),
    28: (FixtureCase(28, duration_s=D), ("read", "28.vital: corrupt compressed data")),
    29: (FixtureCase(29, duration_s=D), ("cohort", "age is missing (rule age >= 18)")),
    30: (FixtureCase(30, duration_s=D), ("demographics", "sex is missing")),
    31: (FixtureCase(31, duration_s=D, missing=("Solar8000/RR_CO2",)), ("cohort", "no RR track")),
    32: (FixtureCase(32, duration_s=D), ("cohort", "department is missing")),
    33: (FixtureCase(33, duration_s=D), ("filter", "values outside 0-50 ng/mL set to missing (wrong unit?)")),
}
DAMAGE = {10: ("truncated", 0.5), 23: ("truncated", 0.99), 24: ("truncated", 0.995),
          25: ("truncated", 0.97), 26: ("empty", 1.0), 27: ("foreign", 1.0), 28: ("corrupt", 1.0)}


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    root = tmp_path_factory.mktemp("vitaldb_local")
    rows = []
    for cid, (spec, _) in CASES.items():
        path = root / f"{cid}.vital"
        if spec is None:
            path.write_bytes(np.random.default_rng(cid).bytes(4000))
        else:
            rec = make_case_records(spec)
            if cid == 13:  # 8.5 h: the project's fast writer (same format; tests/data/test_vitalfile.py)
                fast_write_vital(path, rec.tracks, units=rec.units, dtend=4102444800.0 + spec.duration_s)
                rows.append(clinical_row(cid, duration_s=spec.duration_s))
                continue
            if cid == 14:
                t, v = rec.tracks["Solar8000/BT"]
                rec.tracks["Solar8000/BT"] = (t, v * 1.8 + 32.0)
                rec.units["Solar8000/BT"] = "F"
            if cid == 33:
                t, v = rec.tracks["Orchestra/RFTN20_CE"]
                rec.tracks["Orchestra/RFTN20_CE"] = (t, v * 1000.0)
            if cid == 15:
                t, v = rec.tracks["Solar8000/HR"]
                v = v.copy()
                v[::97] = 0.0
                v[5::131] = 400.0
                rec.tracks["Solar8000/HR"] = (t, v)
            write_vital(rec, path)
            if cid in DAMAGE:
                fault, frac = DAMAGE[cid]
                damage_file(path, fault, keep_fraction=frac if fault == "truncated" else 0.99)
        row = clinical_row(cid, duration_s=spec.duration_s if spec else D)
        if cid == 16:
            continue
        if cid == 17:
            row["weight"] = float("nan")
        if cid == 19:
            row["department"] = "Thoracic surgery"
        if cid == 20:
            row["age"] = 16
        if cid == 21:
            row["ane_type"] = "Spinal"
        if cid == 29:
            row["age"] = float("nan")
        if cid == 30:
            row["sex"] = None
        if cid == 32:
            row["department"] = None
        rows.append(row)
    rows.append(clinical_row(99))  # in the table, but with no file
    write_clinical_table(rows, root / "cases.csv")
    return root


def _cases_of(source, root, ids: list[int]):
    """A source folder ``root`` with only the cases ``ids`` of ``source``: links to their
    files and their rows of the clinical table."""
    import pandas as pd

    for cid in ids:
        (root / f"{cid}.vital").symlink_to(source / f"{cid}.vital")
    table = pd.read_csv(source / "cases.csv")
    table[table.caseid.isin(ids)].to_csv(root / "cases.csv", index=False)
    return root


@pytest.fixture(scope="module")
def small_source(source, tmp_path_factory):
    """Cases 1, 4, 12 and 18 only (links to the same files), for the option tests."""
    return _cases_of(source, tmp_path_factory.mktemp("vitaldb_small"), [1, 4, 12, 18])


@pytest.fixture(scope="module")
def prepared(source, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "general.parquet"
    result = prepare_dataset(source, config=PrepareConfig(n_jobs=2))
    paths = write_report(result, out)
    return result, out, paths


def test_every_case_has_its_expected_fate(prepared):
    result, _, _ = prepared
    fates = {o.caseid: o for o in result.outcomes}
    for cid, (_, (stage, text)) in CASES.items():
        o = fates[cid]
        assert o.stage == stage, f"case {cid}: {o.summary()}"
        assert text in (o.reason if not o.kept else ""), f"case {cid}: {o.reason!r}"
    assert fates[99].stage == "cohort" and "no case file" in fates[99].reason


def test_every_input_case_appears_exactly_once(prepared, source):
    result, _, (json_path, md_path, _) = prepared
    report = json.loads(json_path.read_text())
    ids = [c["caseid"] for c in report["cases"]]
    assert sorted(ids) == sorted({*CASES, 99})
    assert len(ids) == len(set(ids))
    md = md_path.read_text()
    for cid in CASES:
        assert f"| {cid} |" in md or f" {cid}" in md
    assert report["n_kept"] == sum(1 for _, (s, _) in CASES.values() if s == "kept")


def test_report_funnel_and_messages(prepared):
    result, _, (json_path, md_path, _) = prepared
    report = json.loads(json_path.read_text())
    funnel = report["funnel"]
    assert funnel[0] == {"rule": "all cases", "n": len(CASES) + 1 - 1}  # 16 has no row, 99 has one
    assert [f["n"] for f in funnel] == sorted([f["n"] for f in funnel], reverse=True)
    md = md_path.read_text()
    assert "## Cohort funnel" in md and "kept (" in md
    fates = {c["caseid"]: c for c in report["cases"]}
    assert any("Solar8000/HR" in w and "outside" in w for w in fates[15]["warnings"])
    assert any("duplicate" in w for w in fates[8]["warnings"])
    assert any("2 syringe change" in w for w in fates[4]["warnings"])
    assert fates[18]["tracks"]["mbp"] == "Solar8000/NIBP_MBP"


def test_dataset_schema_and_split(prepared):
    result, out, _ = prepared
    df = load_dataset(out)
    kept = {cid for cid, (_, (s, _)) in CASES.items() if s == "kept"}
    assert set(df["caseid"]) == kept
    assert not df.drop(columns="department").isna().any().any()
    per_case = df.groupby("caseid")["split"].nunique()
    assert (per_case == 1).all()
    assert set(df["split"]) == {"train", "test"}
    # BIS starts late in case 5: the trajectory starts at BIS's first valid reading
    assert df.loc[df.caseid == 5, "t_s"].iloc[0] == pytest.approx(200.156, abs=1.0)
    # case 22's BT ends early: all features truncated to the shortest one
    assert 4900.0 <= df.loc[df.caseid == 22, "t_s"].iloc[-1] <= 5000.0


def test_parallel_and_serial_agree(small_source):
    parallel = prepare_dataset(small_source, config=PrepareConfig(n_jobs=2))
    serial = prepare_dataset(small_source, config=PrepareConfig(n_jobs=1))
    assert serial.dataset.equals(parallel.dataset)
    assert [o.summary() for o in serial.outcomes] == [o.summary() for o in parallel.outcomes]


def test_cohort_options(small_source):
    cfg = PrepareConfig(n_jobs=1, cohort=CohortConfig(require_art_mbp=True, min_anesthesia_min=60.0))
    result = prepare_dataset(small_source, config=cfg)
    fates = {o.caseid: o for o in result.outcomes}
    assert fates[18].stage == "cohort" and "ART_MBP" in fates[18].reason
    assert fates[12].stage == "cohort" and "anesthesia >= 60" in fates[12].reason


def test_preprocess_bounds_are_config(small_source):
    pre = dataclasses.replace(PrepareConfig().preprocess, min_steps=60)
    result = prepare_dataset(small_source, config=PrepareConfig(n_jobs=1, preprocess=pre))
    assert {o.caseid: o for o in result.outcomes}[12].kept


def test_missing_source_folder_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        prepare_dataset(tmp_path / "nope")
    os.makedirs(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="no clinical table"):
        prepare_dataset(tmp_path / "empty")


@pytest.fixture(scope="module")
def truncated_source(source, tmp_path_factory):
    """Case 1 whole and cases 23-25 cut to 99%, 99.5% and 97% of their bytes."""
    return _cases_of(source, tmp_path_factory.mktemp("vitaldb_truncated"), [1, 23, 24, 25])


def test_truncated_files_are_dropped_as_truncated_by_default(truncated_source):
    fates = {o.caseid: o for o in prepare_dataset(truncated_source, config=PrepareConfig(n_jobs=1)).outcomes}
    assert fates[1].kept
    for cid in (23, 24, 25):
        assert fates[cid].stage == "read", fates[cid].summary()
        assert fates[cid].reason.startswith(f"truncated file: {cid}.vital is truncated")
        assert "Orchestra/RFTN20_VOL ends at" in fates[cid].reason
        assert "--keep-truncated" in fates[cid].reason


def test_keep_truncated_keeps_them_with_a_note_of_what_was_lost(truncated_source, tmp_path):
    result = prepare_dataset(truncated_source, config=PrepareConfig(n_jobs=1, keep_truncated=True))
    fates = {o.caseid: o for o in result.outcomes}
    for cid, lost_min in ((23, 6.5), (24, 3.1)):
        o = fates[cid]
        assert o.kept and o.n_steps < fates[1].n_steps, o.summary()
        assert o.warnings[0].startswith(f"truncated file: {cid}.vital is truncated")
        assert f"up to {lost_min} min of recording lost" in o.warnings[0]
    # cut to 97%, the case is too short, and the reason says why it is
    o = fates[25]
    assert o.stage == "filter" and o.reason.startswith("too short: ")
    assert "; the file is truncated: 25.vital is truncated" in o.reason
    _, md_path, _ = write_report(result, tmp_path / "general.parquet")
    md = md_path.read_text()
    assert "| 23 | kept (" in md and "truncated file: 23.vital is truncated" in md
