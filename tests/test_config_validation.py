"""Every config dataclass checks its numbers in ``__post_init__``, naming the field:
counts >= 1, fractions in [0, 1], durations > 0."""

from __future__ import annotations

import math

import pytest

from vdmadrl.config import ReproduceConfig
from vdmadrl.data.cohort import CohortConfig
from vdmadrl.data.prepare import PrepareConfig
from vdmadrl.data.preprocess import PreprocessConfig
from vdmadrl.marl.config import LearnerConfig, OfflineConfig, OnlineConfig, TrainConfig

BAD = [
    (CohortConfig, "max_cases", -1), (CohortConfig, "max_cases", 0),
    (CohortConfig, "min_anesthesia_min", -1.0), (CohortConfig, "min_anesthesia_min", math.inf),
    (CohortConfig, "min_age_yr", math.nan),
    (PreprocessConfig, "step_s", 0.0), (PreprocessConfig, "intermediate_s", -15.0),
    (PreprocessConfig, "max_start_s", 0.0), (PreprocessConfig, "max_gap_s", -1.0),
    (PreprocessConfig, "sparse_ffill_s", math.nan), (PreprocessConfig, "max_dose_ml", 0.0),
    (PreprocessConfig, "reset_drop_ml", -1.0), (PreprocessConfig, "start_tolerance_s", -1.0),
    (PreprocessConfig, "min_steps", 0), (PreprocessConfig, "max_steps", 10),
    (PrepareConfig, "test_fraction", 1.5), (PrepareConfig, "test_fraction", -0.1),
    (PrepareConfig, "n_jobs", 0), (PrepareConfig, "split_seed", -3),
    (LearnerConfig, "lr", 0.0), (LearnerConfig, "adam_eps", -1e-8),
    (LearnerConfig, "gamma", 1.5), (LearnerConfig, "rmsprop_alpha", 2.0),
    (LearnerConfig, "cql_alpha", -0.1), (LearnerConfig, "max_joint_actions", 0),
    (LearnerConfig, "bcq_threshold", 1.5), (LearnerConfig, "bcq_threshold", -0.1),
    (LearnerConfig, "bcq_hidden", (0,)),
    (OnlineConfig, "batch_size", 0), (OnlineConfig, "n_epochs", 0),
    (OnlineConfig, "updates_per_case", -1), (OnlineConfig, "epsilon_start", 1.5),
    (OnlineConfig, "epsilon_decay", math.nan),
    (OfflineConfig, "n_updates", -1), (OfflineConfig, "batch_size", 0),
    (TrainConfig, "checkpoint_every", 0), (TrainConfig, "seed", -1),
    (ReproduceConfig, "synth_cases", 0), (ReproduceConfig, "n_levels", 1),
    (ReproduceConfig, "batch_cases", 0), (ReproduceConfig, "jobs", 0),
    (ReproduceConfig, "seed", -1), (ReproduceConfig, "seeds", (0, -1)),
]


@pytest.mark.parametrize(("cls", "name", "value"), BAD,
                         ids=[f"{c.__name__}.{n}={v}" for c, n, v in BAD])
def test_bad_numbers_are_refused_naming_the_field(cls, name, value):
    with pytest.raises(ValueError, match=rf"^{name} must be "):
        cls(**{name: value})


def test_the_defaults_are_valid():
    for cls in {c for c, _, _ in BAD}:
        cls()


# --------------------------------------------------------------------------- variants


def test_variants_expand_into_a_grid_with_their_modes():
    from vdmadrl.config import resolve

    c = resolve("smoke", settings=[
        'variants={"paper": {}, "stack": {"set": ["inputs.stack=3"]}, '
        '"dr": {"set": ["env.source=physiology"], "modes": ["online"]}, "ref": {"reference": "cql"}}'])
    grid = {name: (train, modes, ref) for name, train, modes, ref in c.variant_grid()}
    assert grid["paper"][0] == c.train and grid["paper"][1] == ("online", "offline")
    assert grid["stack"][0].inputs.stack == 3
    assert grid["dr"][0].env.source == "physiology" and grid["dr"][1] == ("online",)
    assert grid["ref"][1:] == (("offline",), "cql")
    assert resolve("smoke").variant_grid() == [("", resolve("smoke").train, ("online", "offline"), "")]
    assert c.variant_departments("dr") == ("general", "thoracic")
    one = resolve("smoke", settings=['variants={"g": {"departments": ["general"]}, "both": {}}'])
    assert one.variant_departments("g") == ("general",)
    assert one.variant_departments("both") == ("general", "thoracic")
    # a run of the other department alone skips the restricted variant, without an error
    other = resolve("smoke", settings=['departments=["thoracic"]',
                                       'variants={"g": {"departments": ["general"]}}'])
    assert other.variant_departments("g") == ()


@pytest.mark.parametrize("variants, match", [
    ('{"Bad Name": {}}', "lowercase"),
    ('{"a": {"sett": []}}', "expected"),
    ('{"a": {"set": ["inputs.nope=1"]}}', "variant 'a'.*no field 'nope'"),
    ('{"a": {"set": "inputs.stack=2"}}', "list of PATH=VALUE"),
    ('{"a": {"modes": ["sideways"]}}', "unknown modes"),
    ('{"a": {"reference": "sac"}}', "reference must be"),
    ('{"a": {"departments": ["cardiac"]}}', "'departments' must be"),
    ('{"a": {"departments": []}}', "'departments' must be"),
])
def test_bad_variants_are_errors_naming_the_variant(variants, match):
    from vdmadrl.config import resolve

    with pytest.raises(ValueError, match=match):
        resolve("smoke", settings=[f"variants={variants}"])


def test_the_robust_preset_resolves():
    from vdmadrl.config import resolve

    c = resolve("robust")
    names = [v[0] for v in c.variant_grid()]
    assert names[0] == "paper" and "d3rlpy_cql" in names and c.eval_cases >= 100
    assert len(c.seeds) >= 3 and {"vdn", "qmix"} <= set(c.mixers)


def test_synth_cases_per_department():
    """One count for every department, or one per department (the paper preset sizes General
    and Thoracic apart); a department without a count, or a count below 1, is an error."""
    from vdmadrl.config import resolve

    c = resolve("smoke", settings=['synth_cases={"general": 7, "thoracic": 5}'])
    assert (c.cases_of("general"), c.cases_of("thoracic")) == (7, 5)
    assert resolve("smoke", settings=["synth_cases=9"]).cases_of("thoracic") == 9
    with pytest.raises(ValueError, match=r"no count for the departments \['thoracic'\]"):
        resolve("smoke", settings=['synth_cases={"general": 7}'])
    with pytest.raises(ValueError, match="synth_cases must be >= 1"):
        resolve("smoke", settings=['synth_cases={"general": 7, "thoracic": 0}'])
    assert resolve("smoke", settings=['departments=["general"]',
                                      'synth_cases={"general": 7}']).cases_of("general") == 7
