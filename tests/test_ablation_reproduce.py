"""`vdmadrl reproduce` with variants (the `robust` preset's machinery) end to end, small."""

import json
import re

import pandas as pd
import pytest
from typer.testing import CliRunner

from vdmadrl.cli import app

VARIANTS = {"paper": {}, "inputs": {"set": ['inputs.features=["bis_error","bis_error_integral"]']},
            "dr": {"set": ["env.source=physiology"], "modes": ["online"]},
            "ref": {"reference": "dqn"}}


@pytest.mark.slow
def test_a_variant_grid_trains_pairs_and_reports(tmp_path):
    out = tmp_path / "abl"
    args = ["reproduce", "--preset", "smoke", "--out", str(out), "--jobs", "2", "--departments",
            "general", "--set", 'mixers=["vdn"]', "--set", "eval_cases=6", "--set",
            'compare_models=["rf"]', "--set", "ope=false", "--set", f"variants={json.dumps(VARIANTS)}"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    runs = out / "runs" / "general"
    assert sorted(p.name for p in (runs / "dr").iterdir()) == ["vdn-online-s0"]
    assert sorted(p.name for p in (runs / "ref").iterdir()) == ["offline-s0"]
    # the same mixer, mode and replicate get the same child seed in every variant (paired)
    seed = {v: json.loads((runs / v / "vdn-online-s0" / "config.json").read_text())["seed"]
            for v in ("paper", "inputs", "dr")}
    assert len(set(seed.values())) == 1
    md = (out / "report.md").read_text()
    assert "## Ablation, general: on the true patient" in md and "## Targets" in md
    table = pd.read_csv(out / "tables" / "ablation_general.csv")
    assert {"paper:vdn/online", "inputs:vdn/offline", "dr:vdn/online",
            "ref:d3rlpy_dqn/offline", "pid", "clinician"} <= set(table["method"])
    assert table.loc[table["method"] == "pid", "n_cases"].item() == \
        table.loc[table["method"] == "paper:vdn/online", "n_cases"].item()
    # a rerun skips every stage
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    for stage in ("train-general-paper-vdn-online-s0", "train-general-ref-offline-s0",
                  "evaluate-general-dr"):
        assert re.search(rf"{stage}:.*current, skipped", res.output), stage
