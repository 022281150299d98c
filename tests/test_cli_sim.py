"""`vdmadrl sim fit` / `sim compare` through the CLI on a small toy dataset."""

from typer.testing import CliRunner

from vdmadrl.cli import app
from vdmadrl.data.dataset import save_dataset
from vdmadrl.sim.simulator import load_simulator
from vdmadrl.sim.toy import toy_dataset


def test_cli_sim_fit_and_compare(tmp_path):
    data = save_dataset(toy_dataset(10, 40), tmp_path / "toy.parquet")
    runner = CliRunner()
    res = runner.invoke(app, ["sim", "fit", "--data", str(data), "--model", "rf", "--out",
                              str(tmp_path / "sim"), "--param", "rf.n_estimators=5"])
    assert res.exit_code == 0, res.output
    sim = load_simulator(tmp_path / "sim")
    assert sim.model.n_estimators == 5 and 0.0 in sim.levels.ml[0]
    assert sim.concentrations == "nominal"
    res = runner.invoke(app, ["sim", "fit", "--data", str(data), "--out", str(tmp_path / "sim2"),
                              "--param", "rf.n_estimators=5", "--concentrations", "model"])
    assert res.exit_code == 0 and load_simulator(tmp_path / "sim2").concentrations == "model"
    res = runner.invoke(app, ["sim", "compare", "--data", str(data), "--out", str(tmp_path / "cmp"),
                              "--models", "rf,pkpd", "--param", "rf.n_estimators=5"])
    assert res.exit_code == 0, res.output
    assert "| rf |" in res.output and "| pkpd |" in res.output
    assert (tmp_path / "cmp" / "fig5_feature_importance.png").exists()


def test_cli_sim_bad_param(tmp_path):
    data = save_dataset(toy_dataset(4, 30), tmp_path / "toy.parquet")
    res = CliRunner().invoke(app, ["sim", "fit", "--data", str(data), "--param", "n_estimators=5"])
    assert res.exit_code == 2 and "MODEL.NAME=VALUE" in res.output
    res = CliRunner().invoke(app, ["sim", "fit", "--data", str(data), "--param", "gbr.n_estimators=5"])
    assert res.exit_code == 2 and "but the model is 'rf'" in res.output
    res = CliRunner().invoke(app, ["sim", "fit", "--data", str(data), "--concentrations", "rf"])
    assert res.exit_code == 2 and "concentrations must be one of" in res.output


def test_cli_sim_fit_ensemble(tmp_path):
    from vdmadrl.sim.uncertainty import load_members

    data = save_dataset(toy_dataset(6, 30), tmp_path / "toy.parquet")
    res = CliRunner().invoke(app, ["sim", "fit", "--data", str(data), "--out",
                                   str(tmp_path / "sim"), "--param", "rf.n_estimators=3",
                                   "--ensemble", "2"])
    assert res.exit_code == 0, res.output
    sim = load_simulator(tmp_path / "sim")
    assert sim.info["ensemble"]["n_members"] == 2 and len(load_members(sim, 2)) == 2
    res = CliRunner().invoke(app, ["sim", "fit", "--data", str(data), "--ensemble", "0"])
    assert res.exit_code == 2 and "ensemble" in res.output
