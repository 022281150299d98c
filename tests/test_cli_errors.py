"""The CLI's error contract: one line, exit status 2 for bad input, the traceback only with
--verbose, for every command."""

from __future__ import annotations

import pytest
import torch
from typer.testing import CliRunner

from vdmadrl import cli
from vdmadrl.cli import app
from vdmadrl.data.dataset import save_dataset
from vdmadrl.sim.toy import toy_dataset


def _commands(typer_app, prefix=""):
    for info in typer_app.registered_commands:
        yield f"{prefix}{info.name or info.callback.__name__}", info.callback
    for group in typer_app.registered_groups:
        yield from _commands(group.typer_instance, f"{prefix}{group.name} ")


def _one_line_error(res, status=2) -> str:
    assert res.exit_code == status, res.output
    assert res.stderr.count("\n") == 1 and res.stderr.startswith("error: "), res.stderr
    assert "Traceback" not in res.output
    return res.stderr.strip()


def test_every_command_goes_through_the_error_handler():
    names = [name for name, fn in _commands(app) if not getattr(fn, "handles_errors", False)]
    assert names == []
    assert len(list(_commands(app))) >= 7


def test_an_unexpected_error_is_one_line_and_exit_1(tmp_path, monkeypatch):
    import vdmadrl.physiology.synth as synth

    def bug(*args, **kwargs):
        raise ZeroDivisionError("division by zero\nsecond line")

    monkeypatch.setattr(synth, "synthesize", bug)
    args = ["data", "synth", "--out", str(tmp_path / "c"), "--cases", "2"]
    res = CliRunner().invoke(app, args)
    assert _one_line_error(res, status=1) == ("error: ZeroDivisionError: division by zero "
                                              "(unexpected; run with --verbose for the traceback)")
    res = CliRunner().invoke(app, ["--verbose", *args])
    assert res.exit_code == 1 and "Traceback (most recent call last)" in res.stderr
    assert res.stderr.strip().splitlines()[-1] == "error: ZeroDivisionError: division by zero"


@pytest.mark.parametrize("args", [
    ["data", "synth", "--cases", "0"],
    ["data", "synth", "--jobs", "-2"],
    ["data", "synth", "--seed", "-1"],
    ["sim", "fit", "--levels", "1"],
    ["train", "--batch-cases", "0"],
    ["train", "--cql-alpha", "-0.5"],
    ["reproduce", "--jobs", "0"],
])
def test_numeric_options_of_every_command_are_validated(tmp_path, args):
    need = {"data synth": ["--out", str(tmp_path / "c")],
            "sim fit": ["--data", str(tmp_path / "d.parquet"), "--out", str(tmp_path / "s")],
            "train": ["--data", str(tmp_path / "d.parquet"), "--sim", str(tmp_path / "s"),
                      "--out", str(tmp_path / "r")],
            "reproduce": ["--out", str(tmp_path / "o")]}
    key = " ".join(args[:2]) if args[0] in ("data", "sim") else args[0]
    res = CliRunner().invoke(app, [*args, *need[key]])
    flag, value = args[-2], args[-1]
    assert _one_line_error(res).startswith(f"error: {flag} must be >= ")
    assert f"got {value}" in res.stderr or f"got {float(value)}" in res.stderr
    assert not (tmp_path / "c").exists() and not (tmp_path / "o").exists()


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A dataset, a 3-tree simulator and a short offline run, through the CLI."""
    root = tmp_path_factory.mktemp("run")
    data = save_dataset(toy_dataset(8, 40), root / "toy.parquet")
    runner = CliRunner()
    res = runner.invoke(app, ["sim", "fit", "--data", str(data), "--out", str(root / "sim"),
                              "--param", "rf.n_estimators=3", "--levels", "3"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["train", "--data", str(data), "--sim", str(root / "sim"), "--mixer",
                              "vdn", "--mode", "offline", "--preset", "smoke", "--out",
                              str(root / "run")])
    assert res.exit_code == 0, res.output
    return root


def _damage(path, how):
    if how == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) * 2 // 3])
    else:  # a pickle that would run code if it were unpickled freely
        class RunsCode:
            def __reduce__(self):
                return (print, ("this must never run",))

        torch.save({"learner": RunsCode()}, path)


@pytest.mark.parametrize("how", ["truncated", "tampered"])
def test_evaluate_with_a_damaged_model_is_one_line(trained, tmp_path, how):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained / "run", run)
    _damage(run / "model.pt", how)
    res = CliRunner().invoke(app, ["evaluate", "--run", str(run), "--out", str(tmp_path / "ev")])
    line = _one_line_error(res)
    assert line.startswith(f"error: {run / 'model.pt'} is not a vdmadrl model or is damaged (")
    assert "this must never run" not in res.output


@pytest.mark.parametrize("how", ["truncated", "tampered"])
def test_train_resume_with_a_damaged_checkpoint_is_one_line(trained, tmp_path, how):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained / "run", run)
    _damage(run / "checkpoint.pt", how)
    res = CliRunner().invoke(app, ["train", "--data", str(trained / "toy.parquet"), "--sim",
                                   str(trained / "sim"), "--mixer", "vdn", "--mode", "offline",
                                   "--preset", "smoke", "--out", str(run), "--resume"])
    line = _one_line_error(res)
    assert line.startswith(f"error: {run / 'checkpoint.pt'} is not a vdmadrl checkpoint or is "
                           "damaged (")
    assert "this must never run" not in res.output


def test_evaluate_a_folder_that_is_not_a_run(trained, tmp_path):
    res = CliRunner().invoke(app, ["evaluate", "--run", str(tmp_path), "--out", str(tmp_path / "ev")])
    assert _one_line_error(res) == (f"error: training-run file {tmp_path / 'inputs.json'} "
                                    "does not exist")
    (tmp_path / "inputs.json").write_text('{"data": ')
    res = CliRunner().invoke(app, ["evaluate", "--run", str(tmp_path), "--out", str(tmp_path / "ev")])
    assert "inputs.json is damaged or not JSON" in _one_line_error(res)


def test_user_errors_cover_os_errors():
    assert issubclass(PermissionError, cli.USER_ERRORS) and issubclass(ValueError, cli.USER_ERRORS)
    assert not issubclass(ZeroDivisionError, cli.USER_ERRORS)


def test_a_missing_d3rlpy_names_the_extra_before_any_work(tmp_path, monkeypatch):
    """Without d3rlpy, a d3rlpy reference (train-reference, the robust preset's d3rlpy_*
    variants) fails with one line naming the extra to install, and `reproduce --preset
    robust` says so before it starts (not hours later, when the reference stage runs)."""
    import sys

    import vdmadrl.marl.reference as reference
    import vdmadrl.pipeline as pipeline

    monkeypatch.setitem(sys.modules, "d3rlpy", None)  # import d3rlpy -> ModuleNotFoundError
    monkeypatch.setattr(reference, "_QUIETED", [])

    def never(*args, **kwargs):
        raise AssertionError("reproduce started without d3rlpy")

    monkeypatch.setattr(pipeline, "reproduce", never)
    with pytest.raises(ModuleNotFoundError, match=r"vdmadrl\[robust\]"):
        reference.require_d3rlpy()
    res = CliRunner().invoke(app, ["reproduce", "--preset", "robust", "--out", str(tmp_path / "r")])
    line = _one_line_error(res)
    assert "pip install 'vdmadrl[robust]'" in line and "d3rlpy" in line
