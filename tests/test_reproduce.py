"""`vdmadrl reproduce --preset smoke` end to end, as CI runs it, and the stage skipping."""

import re

import pytest
from typer.testing import CliRunner

from vdmadrl.cli import app
from vdmadrl.config import resolve
from vdmadrl.marl.registry import mixer_label, paper_mixers

MIXER_LABELS = tuple(mixer_label(k) for k in paper_mixers())


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("smoke")
    res = CliRunner().invoke(app, ["reproduce", "--preset", "smoke", "--out", str(out), "--jobs", "2"])
    assert res.exit_code == 0, res.output
    return out, res.output


def _section(md: str, heading: str) -> str:
    start = md.index(heading)
    nxt = md.find("\n## ", start + 1)
    return md[start: nxt if nxt > 0 else len(md)]


def test_report_has_every_row_column_and_figure(smoke):
    out, _ = smoke
    md = (out / "report.md").read_text()
    html = (out / "report.html").read_text()
    for dept in ("general", "thoracic"):
        table = _section(md, f"## Table III ({dept})")
        header = next(line for line in table.splitlines() if line.startswith("| method"))
        assert "CR, learned model" in header and "CR, true patient" in header
        assert "MDPE (%), learned model" in header and "MDPE (%), true patient" in header
        rows = [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("| method")]
        labels = [r.split("|")[1].strip() for r in rows]
        assert labels[0] == "human (recorded)"
        methods = [f"{m} ({mode})" for m in MIXER_LABELS for mode in ("online", "offline")]
        assert [lab for lab in labels if lab in methods] == methods  # the 14 method rows, in order
        for fig in (f"trajectories_learned_{dept}", f"trajectories_true_{dept}",
                    f"fig5_feature_importance_{dept}", f"fig6_one_step_{dept}", f"fig7_open_loop_{dept}"):
            assert f"figures/{fig}.png" in md, fig
            assert (out / "figures" / f"{fig}.png").stat().st_size > 1000
        assert f"Cohort funnel, {dept}" in md and (out / "data" / f"{dept}.report.md").exists()
    for fig in ("mdape_box", "case_study"):
        assert f"figures/{fig}.png" in md
    n_img = len(re.findall(r'<img[^>]*src="data:image/png;base64,', html))
    assert n_img == len(re.findall(r"!\[", md)) >= 12
    assert "http://" not in html and "https://" not in html  # self-contained
    assert "## Honest reading" in md and "on the true patient" in md


def test_report_has_the_ope_section(smoke):
    """Per department the OPE table (every agent, FQE with its support, WIS with its ESS, the
    rollouts' CR per step beside them) and the calibration figure with its numbers."""
    out, _ = smoke
    md = (out / "report.md").read_text()
    for dept in ("general", "thoracic"):
        table = _section(md, f"## Off-policy evaluation ({dept})")
        header = next(line for line in table.splitlines() if line.startswith("| method"))
        for col in ("FQE / step", "FQE support", "WIS / step", "WIS ESS",
                    "CR / step, learned model", "CR / step, true patient"):
            assert col in header, col
        labels = [r.split("|")[1].strip() for r in table.splitlines()
                  if r.startswith("| ") and not r.startswith("| method")]
        assert labels[0] == "human (recorded)" and len(labels) == 1 + 2 * len(MIXER_LABELS)
        assert (out / "eval" / dept / "ope.csv").exists()
    assert (out / "figures" / "ope_calibration.png").stat().st_size > 1000
    assert re.search(r"general: FQE Spearman (-?\d\.\d\d|undefined), mean bias [+-]\d", md)


def test_rerun_skips_current_stages(smoke, tmp_path):
    out, _ = smoke
    res = CliRunner().invoke(app, ["reproduce", "--preset", "smoke", "--out", str(out), "--jobs", "2"])
    assert res.exit_code == 0, res.output
    for stage in ("cohort-general", "prepare-thoracic", "compare-general", "evaluate-thoracic",
                  "train-general-qmix-online-s0"):
        assert re.search(rf"{stage}:.*current, skipped", res.output), stage


def test_presets_and_overrides():
    cfg = resolve("paper")
    assert cfg.mixers == paper_mixers() and cfg.modes == ("online", "offline") and len(cfg.seeds) == 5
    assert cfg.stack_runs and (cfg.cases_of("general"), cfg.cases_of("thoracic")) == (610, 483)
    # the paper preset alone flushes denormals (wall time); the others keep IEEE arithmetic
    assert cfg.train.flush_denormal and not resolve("quick").train.flush_denormal
    assert resolve("quick", seed=5).seed == 5
    with pytest.raises(ValueError, match="unknown preset"):
        resolve("huge")
    with pytest.raises(ValueError, match="unknown config keys"):
        resolve("smoke", n_trees=3)


def test_nested_settings_override_the_preset():
    from vdmadrl.config import override

    cfg = resolve("smoke", settings=["train.learner.lr=0.002", 'mixers=["vdn"]',
                                     "model_params.rf.n_estimators=7", "seed=3"])
    assert cfg.train.learner.lr == 0.002 and cfg.mixers == ("vdn",) and cfg.seed == 3
    assert cfg.model_params["rf"] == {"n_estimators": 7} and cfg.model_params["gbr"]
    assert resolve("smoke").train.learner.lr != 0.002            # the preset is untouched
    assert override(cfg, ["prepare.preprocess.min_steps=30"]).prepare.preprocess.min_steps == 30
    with pytest.raises(ValueError, match=r"has no field .lrr.; known: .*lr"):
        resolve("smoke", settings=["train.learner.lrr=1"])
    with pytest.raises(ValueError, match="expected PATH=VALUE"):
        resolve("smoke", settings=["train.learner.lr"])
    with pytest.raises(ValueError, match="expected float"):
        resolve("smoke", settings=["train.learner.lr=fast"])
    with pytest.raises(ValueError, match="unknown mixers"):
        resolve("smoke", settings=['mixers=["vdn","qmx"]'])
    with pytest.raises(ValueError, match="a section"):
        resolve("smoke", settings=["train=3"])


@pytest.mark.slow  # 1-3 min: a rerun of the report and of one evaluation (the stage keys and
# digests themselves are tested in seconds by tests/test_stage_stamps.py)
def test_a_moved_run_folder_is_current_and_an_edited_output_reruns(smoke, tmp_path):
    """The smoke run copied to another parent folder is current there (its stage keys hold
    no absolute path): every stage is skipped but the evaluation whose ``case_metrics.csv``
    was cut in half in the copy, which reruns and restores the file (issue 25, item 4)."""
    import shutil

    out, _ = smoke
    moved = tmp_path / "elsewhere" / "run"
    shutil.copytree(out, moved)
    cm = moved / "eval" / "general" / "case_metrics.csv"
    whole = cm.read_text()
    cm.write_text(whole[: len(whole) // 2])
    res = CliRunner().invoke(app, ["reproduce", "--preset", "smoke", "--out", str(moved),
                                   "--jobs", "2"])
    assert res.exit_code == 0, res.output
    ran = [line.split(":")[0].strip() for line in res.output.splitlines()
           if re.match(r"\s*[a-z][a-z0-9-]*: +[0-9.]+ s$", line)]
    ran = [name for name in ran if name != "report"]
    assert ran == ["evaluate-general"], res.output
    assert cm.read_text() == whole
