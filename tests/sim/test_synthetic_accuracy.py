"""The paper's forest on the built-in synthetic cohort: BIS R^2 on the test split >= 0.8.

Issue 4's target, checked end to end (synthetic .vital files -> `data prepare` -> forest) on
a cohort small enough for the default test run. The full-size figures (200 cases per
department, all eight models) are in docs/patient_models/.
"""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import r2_score

from vdmadrl.data.cohort import CohortConfig
from vdmadrl.data.prepare import PrepareConfig, prepare_dataset
from vdmadrl.physiology.synth import synthesize
from vdmadrl.signals import NEXT_STATE
from vdmadrl.sim.features import make_pairs
from vdmadrl.sim.forest import RandomForestPatientModel


@pytest.mark.parametrize("department", ["general", "thoracic"])
def test_forest_bis_r2_on_the_synthetic_test_split(tmp_path, department):
    synthesize(tmp_path / "cases", department, 50, seed=11, n_jobs=2)
    cfg = PrepareConfig(cohort=CohortConfig(department=department), n_jobs=2)
    df = prepare_dataset(tmp_path / "cases", config=cfg).dataset
    train, test = make_pairs(df, split="train"), make_pairs(df, split="test")
    assert len(np.unique(test.caseid)) >= 6
    rf = RandomForestPatientModel(n_estimators=30, random_state=0).fit(train.X, train.Y)
    r2 = r2_score(test.Y, rf.predict(test.X), multioutput="raw_values")
    assert r2[NEXT_STATE.index("bis")] >= 0.8, dict(zip(NEXT_STATE, r2.round(3), strict=True))
