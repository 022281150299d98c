"""Unit tests of the pure preprocessing steps on small hand-made arrays."""

import numpy as np
import pytest

from vdmadrl.data.fixtures import FixtureCase, clinical_row, make_case_records
from vdmadrl.data.preprocess import (
    PreprocessConfig,
    align_case,
    clean_records,
    drop_leading_nonpositive,
    fill_gaps,
    forward_fill,
    mark_invalid,
    parse_demographics,
    process_case,
    resample_via_intermediate,
    sample_last,
    unwrap_volume,
)


def test_clean_records_sorts_and_keeps_last_duplicate():
    t = np.array([0.0, 1.0, 1.0, 3.0, 2.0, np.nan, 4.0])
    v = np.array([10, 11, 12, 13, 14, 15, np.inf])
    tc, vc, counts = clean_records(t, v)
    np.testing.assert_array_equal(tc, [0, 1, 2, 3])
    np.testing.assert_array_equal(vc, [10, 12, 14, 13])  # last of the two t=1 records wins
    assert counts == {"nonfinite": 2, "backward": 1, "duplicate": 1}


def test_clean_records_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="one length"):
        clean_records(np.zeros(3), np.zeros(4))


def test_leading_zeros_bis_dropped_drug_zero_row_kept():
    t = np.arange(6.0)
    v = np.array([-1.0, 0.0, 0.0, 2.0, 0.0, 3.0])
    tb, vb = drop_leading_nonpositive(t, v, zero_is_value=False)
    np.testing.assert_array_equal(tb, [3, 4, 5])
    td, vd = drop_leading_nonpositive(t, v, zero_is_value=True)
    np.testing.assert_array_equal(td, [1, 2, 3, 4, 5])  # the first zero row onwards
    np.testing.assert_array_equal(vd, [0, 0, 2, 0, 3])
    te, ve = drop_leading_nonpositive(t, np.zeros(6), zero_is_value=True)
    assert len(te) == 0


def test_unwrap_volume_across_syringe_changes():
    v = np.array([0.0, 10.0, 49.5, 0.2, 5.0, 4.99, 30.0, 0.0, 1.0])
    u, n = unwrap_volume(v)
    assert n == 2
    np.testing.assert_allclose(u, [0, 10, 49.5, 49.7, 54.5, 54.5, 79.5, 79.5, 80.5])
    assert np.all(np.diff(u) >= 0)  # jitter of -0.01 removed


def test_sample_last_window():
    t = np.array([0.5, 10.0, 29.0, 95.0])
    v = np.array([1.0, 2.0, 3.0, 4.0])
    grid = np.array([0.0, 30.0, 60.0, 90.0, 120.0])
    np.testing.assert_array_equal(sample_last(t, v, grid, 30.0), [np.nan, 3.0, np.nan, np.nan, 4.0])


def test_intermediate_median_rejects_a_flush_spike():
    # 2-s records, a single flush spike of 300 mmHg in the bin ending at t=30
    t = np.arange(1.0, 61.0, 2.0)
    v = np.full(len(t), 80.0)
    v[t == 27.0] = 300.0
    out = resample_via_intermediate(t, v, np.array([0.0, 30.0, 60.0]))
    np.testing.assert_array_equal(out, [np.nan, 80.0, 80.0])
    # the last 15-s bin is used: a level change in (15, 30] shows at t=30
    v2 = np.where(t > 15.0, 90.0, 70.0)
    assert resample_via_intermediate(t, v2, np.array([0.0, 30.0]))[1] == 90.0


def test_intermediate_falls_back_to_earlier_bin():
    t = np.array([16.0, 18.0, 20.0])  # nothing in (15, 30]... except these; then nothing in (45, 60]
    v = np.array([1.0, 2.0, 3.0])
    t2 = np.r_[t, [31.0, 33.0]]
    v2 = np.r_[v, [7.0, 9.0]]
    out = resample_via_intermediate(t2, v2, np.array([0.0, 30.0, 60.0]))
    assert out[1] == 2.0 and out[2] == 8.0


def test_forward_fill_limit():
    t = np.array([0.0, 300.0])
    v = np.array([70.0, 80.0])
    out = forward_fill(t, v, np.array([0.0, 200.0, 300.0, 1000.0]), limit_s=600.0)
    np.testing.assert_array_equal(out, [70.0, 70.0, 80.0, np.nan])


def test_fill_gaps_short_interpolated_long_reported():
    x = np.array([1.0, np.nan, 3.0, np.nan, np.nan, np.nan, np.nan, np.nan, 9.0, np.nan])
    filled, worst, at = fill_gaps(x, max_gap_steps=2)
    assert filled[1] == 2.0 and filled[-1] == 9.0  # interior linear, edge carried
    assert worst == 5 and at == 3
    assert np.isnan(filled[3:8]).all()


def test_mark_invalid_bis_zero_and_ranges():
    np.testing.assert_array_equal(mark_invalid("bis", np.array([0.0, 45.0, 101.0])), [False, True, False])
    np.testing.assert_array_equal(mark_invalid("bt", np.array([36.5, 97.0])), [True, False])


def test_align_rules():
    cfg = PreprocessConfig()
    starts = {"bis": 100.0, "hr": 80.0, "bt": 125.0}
    ends = {"bis": 5000.0, "hr": 4000.0, "bt": 6000.0}
    t0, n = align_case(starts, ends, cfg)
    assert t0 == 100.0 and n == ((4000 - 100) // 30) + 1  # truncated to the shortest
    from vdmadrl.data.preprocess import _Drop

    with pytest.raises(_Drop, match="bt starts 31 s after BIS"):
        align_case({**starts, "bt": 131.0}, ends, cfg)
    with pytest.raises(_Drop, match="not before 300"):
        align_case({"bis": 310.0, "hr": 300.0}, {"bis": 9000.0, "hr": 9000.0}, cfg)
    with pytest.raises(_Drop, match="too short"):
        align_case(starts, {**ends, "hr": 1000.0}, cfg)


def test_parse_demographics_errors():
    assert parse_demographics(clinical_row(1, sex="M")) == {"age": 58.0, "sex": 1.0, "weight": 60.0, "height": 160.0}
    with pytest.raises(ValueError, match="weight is missing"):
        parse_demographics(clinical_row(1, weight=float("nan")))
    with pytest.raises(ValueError, match="sex"):
        parse_demographics(clinical_row(1, sex="X"))
    with pytest.raises(ValueError, match="no row"):
        parse_demographics(None)


def test_process_case_volumes_and_doses_consistent():
    rec = make_case_records(FixtureCase(7, duration_s=2 * 3600.0, syringe_reset_s=(2000.0,)))
    out = process_case(rec, parse_demographics(clinical_row(7)), department="general")
    assert out.kept, out.reason
    f = out.frame
    assert f["ppf_vol"].iloc[0] == 0.0
    np.testing.assert_allclose(np.diff(f["ppf_vol"]), f["ppf_dose"].iloc[:-1], atol=1e-9)
    # total propofol infused (the fixture's rate in mL/s): the sum must count both syringes
    ts = np.arange(f["t_s"].iloc[0], f["t_s"].iloc[-1] + 30.0)
    infused = np.sum(0.0040 + 0.0015 * np.sin(ts / 1800.0))
    assert f["ppf_dose"].sum() == pytest.approx(infused, rel=0.01)
    assert (f[["ppf_dose", "rftn_dose"]] >= 0).all().all()
    assert any("syringe change" in w for w in out.warnings)
    assert not f.drop(columns=["department"]).isna().any().any()


def test_preprocess_config_validation():
    with pytest.raises(ValueError):
        PreprocessConfig(step_s=30.0, intermediate_s=20.0)
    with pytest.raises(ValueError):
        PreprocessConfig(min_steps=200, max_steps=100)


def _with_track(name: str, fn):
    """A clean 2-hour fixture case whose track ``name`` has values ``fn(values)``."""
    rec = make_case_records(FixtureCase(9, duration_s=2 * 3600.0))
    t, v = rec.tracks[name]
    rec.tracks[name] = (t, fn(np.asarray(v, dtype=np.float64).copy()))
    return rec


def _bis_with_inf(v):
    v[100:110] = np.inf
    v[200:203] = -np.inf
    return v


def test_infinite_bis_values_are_set_to_missing_with_a_note():
    """Issue 25, item 10: 13 BIS values of +-inf are set to missing like out-of-range values
    and, as ``docs/options.md`` promises for those, the case's notes say so (before: dropped without
    a word). The case is kept."""
    out = process_case(_with_track("BIS/BIS", _bis_with_inf), parse_demographics(clinical_row(9)),
                       department="general")
    assert out.kept, out.reason
    n = len(make_case_records(FixtureCase(9, duration_s=2 * 3600.0)).tracks["BIS/BIS"][1])
    assert f"BIS/BIS: 13 of {n} values infinite (+-inf) set to missing" in out.warnings


@pytest.mark.parametrize(("track", "fn", "reason"), [
    ("Solar8000/HR", lambda v: np.full_like(v, np.inf),
     r"Solar8000/HR: no valid record \(all \d+ values are \+-inf\)"),
    ("Solar8000/HR", lambda v: np.where(np.arange(len(v)) % 2, np.inf, -np.inf),
     r"Solar8000/HR: no valid record \(all \d+ values are \+-inf\)"),
    ("Orchestra/PPF20_VOL", lambda v: -1.0 - np.abs(v),
     r"Orchestra/PPF20_VOL: no valid record \(all \d+ values negative\)"),
    ("BIS/BIS", np.zeros_like, r"BIS/BIS: no valid record \(all \d+ values zero\)"),
    ("Solar8000/HR", lambda v: np.full_like(v, np.nan),
     r"Solar8000/HR: no valid record \(all \d+ values are missing \(NaN\)\)"),
])
def test_a_track_without_valid_records_is_dropped_naming_the_real_cause(track, fn, reason):
    """All-inf HR, negative syringe volumes, an all-zero BIS and an all-NaN track: each
    dropped at ``values`` with what is wrong with its values (before, the first two read
    "no valid record (all zero or missing)")."""
    import re

    out = process_case(_with_track(track, fn), parse_demographics(clinical_row(9)),
                       department="general")
    assert not out.kept and out.stage == "values"
    assert re.fullmatch(reason, out.reason), out.reason
