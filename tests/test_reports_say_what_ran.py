"""Reports say what was run (issue 25, item 11).

* The introduction counts what was trained: a variant set trained online only says "online
  only", not "2 modes"; the plain grid reads as before ("7 mixers x 2 modes x 1 seed(s)"),
  with one mode named.
* With ``ope=false`` the evaluation writes no ``ope.csv`` (before: a header and no rows), and
  removes one an earlier run left.
* ``config.json`` (and the report's configuration) does not show ``prepare.split_seed: 0``
  or ``train.seed: 0`` for seeds that `reproduce` replaced by child seeds: it says where the
  seeds used are (``resolved_seeds``), and those are the ones the stages got.
"""

from __future__ import annotations

from vdmadrl.config import resolve
from vdmadrl.eval.evaluation import reproduce_intro
from vdmadrl.pipeline import config_record, seed_plan


def _intro(cfg) -> str:
    return reproduce_intro(cfg, departments=list(cfg.departments), synthetic=True, skipped={})


def test_the_introduction_counts_the_modes_that_were_run():
    online_only = resolve("smoke", settings=[
        'mixers=["vdn","qmix"]',
        'variants={"a": {"set": ["learner.lr=1e-3"], "modes": ["online"]}, '
        '"b": {"modes": ["online"]}}'])
    text = _intro(online_only)
    assert "2 variants (2 online only) of 2 mixers x 1 seed(s)" in text
    assert "2 modes" not in text
    assert "7 mixers x 2 modes x 1 seed(s)" in _intro(resolve("quick"))
    assert "7 mixers x 1 mode (offline) x 5 seed(s)" in _intro(
        resolve("paper", settings=['modes=["offline"]']))
    robust = _intro(resolve("robust"))
    assert "online only" in robust and "offline only" in robust and "d3rlpy reference" in robust


def test_config_json_names_the_derived_seeds_instead_of_an_unused_zero():
    cfg = resolve("quick")
    plan = seed_plan(cfg)
    rec = config_record(cfg, plan.to_dict())
    assert rec["prepare"]["split_seed"].startswith("not used: each stage's seed, in "
                                                   "resolved_seeds (split/<department>")
    assert rec["train"]["seed"].startswith("not used")
    assert rec["resolved_seeds"]["stages"]["split/general"] == plan.seed("split/general")
    assert rec["prepare"]["test_fraction"] == cfg.prepare.test_fraction  # the rest as it was


def test_without_ope_no_empty_ope_csv_is_written(tmp_path, data_and_sim):
    """`evaluate_runs(ope=False)` on a tiny run: rollouts and case metrics, no ope.csv (an
    old one is removed); with OPE on, ope.csv has a row per run."""
    import pandas as pd

    from vdmadrl.commands import evaluate_runs, train_run
    from vdmadrl.config import override

    data, sim, _ = data_and_sim
    run = tmp_path / "run"
    train_run(data, sim, run, mixer="vdn", mode="offline", seed=0, batch_cases=2,
              config=override(resolve("smoke").train, ["offline.n_updates=5"]))
    out = tmp_path / "ev"
    out.mkdir()
    (out / "ope.csv").write_text("policy\n")  # what an earlier run left
    paths = evaluate_runs(data, sim, [run], out, ope=False)
    assert paths["ope"] is None and not (out / "ope.csv").exists()
    assert (out / "case_metrics.csv").exists()
    paths = evaluate_runs(data, sim, [run], tmp_path / "ev2", ope=True)
    assert len(pd.read_csv(paths["ope"])) >= 1
