"""Options are checked for type and a plausible range before any work (issue 25, item 8).

Every refused setting below fails in :func:`vdmadrl.config.resolve` (so `reproduce` stops
before it writes anything) with a ValueError naming the setting and, for a number out of
range, the range; through the CLI it is one line ``error: ...`` and exit status 2. Values
within the ranges, the presets among them, still pass.
"""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from vdmadrl.cli import app
from vdmadrl.config import PRESETS, resolve

T = 10**12  # a size or budget that passed before and ended in MemoryError or ran for ever

REFUSED = [
    ("model_params=5", r"--set model_params: expected a mapping"),
    ("model_params.rf=5", r"model_params must map a model to its hyperparameters"),
    ("synth_cases=true", r"--set synth_cases: expected int or a mapping .*got True"),
    (f"synth_cases={T}", r"synth_cases must be in \[1, 50,000\], got 1000000000000"),
    (f'synth_cases={{"general": {T}, "thoracic": 5}}', r"synth_cases must be in \[1, 50,000\]"),
    (f"eval_cases={T}", r"eval_cases must be in \[1, 50,000\]"),
    (f"batch_cases={T}", r"batch_cases must be in \[1, 4,096\]"),
    (f"train.online.batch_size={T}", r"train.online.batch_size: batch_size must be in \[1, 65,536\]"),
    (f"train.offline.batch_size={T}", r"batch_size must be in \[1, 65,536\]"),
    (f"train.offline.n_updates={T}", r"n_updates must be in \[0, 100,000,000\]"),
    (f"train.online.n_epochs={T}", r"n_epochs must be in \[1, 100,000\]"),
    (f"train.online.buffer_capacity={T}", r"buffer_capacity must be in \[1, 10,000,000\]"),
    ("train.learner.agent_hidden=[100000000, 64]", r"agent_hidden widths must be in \[1, 8,192\]"),
    ("train.learner.agent_hidden=[true]", r"train.learner.agent_hidden: expected int, got True"),
    ("train.learner.agent_hidden=64", r"expected a list"),
    (f"seed={2**64}", r"seed must be in \[0, 4,294,967,295\], got 18446744073709551616"),
    (f"train.seed={2**64}", r"seed must be in \[0, 4,294,967,295\]"),
    ("seeds=[0, true]", r"expected int, got True"),
    ("n_levels=1000", r"n_levels must be in \[1, 64\]"),
    ("train.env.n_levels=1000", r"n_levels must be in \[2, 64\]"),
    ("jobs=100000", r"jobs must be in \[1, 1,024\]"),
    ('variants={"x": {"set": ["offline.n_updates=1000000000000"]}}',
     r"variant 'x': --set offline.n_updates: n_updates must be in \[0, 100,000,000\]"),
]


@pytest.mark.parametrize(("setting", "message"), REFUSED, ids=[s for s, _ in REFUSED])
def test_a_setting_of_the_wrong_type_or_out_of_range_is_refused_up_front(setting, message):
    with pytest.raises(ValueError, match=message):
        resolve("smoke", settings=[setting])


@pytest.mark.parametrize("preset", PRESETS)
def test_the_presets_and_plausible_values_pass(preset):
    """Every preset resolves; so do sizes at the top of the ranges."""
    resolve(preset)
    cfg = resolve("smoke", settings=["synth_cases=50000", "batch_cases=4096",
                                     "train.online.batch_size=65536",
                                     "train.offline.n_updates=100000000", f"seed={2**32 - 1}",
                                     "train.learner.agent_hidden=[8192]"])
    assert cfg.synth_cases == 50_000 and cfg.train.learner.agent_hidden == (8192,)


CLI_REFUSED = [
    (["train", "--data", "d.parquet", "--sim", "sim", "--seed", str(2**64)],
     "error: --seed must be in [0, 4,294,967,295], got 18446744073709551616"),
    (["train", "--data", "d.parquet", "--sim", "sim", "--batch-cases", str(T)],
     "error: --batch-cases must be in [1, 4,096], got 1000000000000"),
    (["data", "synth", "--out", "c", "--cases", str(T)],
     "error: --cases must be in [1, 50,000], got 1000000000000"),
    (["train-reference", "--data", "d.parquet", "--sim", "sim", "--n-steps", str(T)],
     "error: --n-steps must be in [1, 100,000,000], got 1000000000000"),
    (["sim", "fit", "--data", "d.parquet", "--levels", "500"],
     "error: --levels must be in [2, 64], got 500"),
    (["reproduce", "--preset", "smoke", "--out", "r", "--set", "synth_cases=true"],
     "error: --set synth_cases: expected int or a mapping ({...}), got True"),
    (["reproduce", "--preset", "smoke", "--out", "r", "--set", "model_params=5"],
     'error: --set model_params: expected a mapping, e.g. model_params={"key": ...}, got 5'),
]


@pytest.mark.parametrize(("args", "line"), CLI_REFUSED, ids=[" ".join(a[:2]) + " " + a[-2]
                                                             for a, _ in CLI_REFUSED])
def test_the_cli_refuses_with_one_line_naming_the_option(args, line, tmp_path, monkeypatch):
    """Each command line is refused before any file is read or written: one line, exit 2,
    and the folder it would write is not created."""
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2, res.output
    assert res.output.strip().splitlines() == [line]
    assert list(tmp_path.iterdir()) == []
