"""Damaged files give one line naming the file and what is wrong (issue 25, item 6).

Each case below ends, through the command a user runs, in exit status 2 and one line
``error: <the file> ...`` (never numpy's advice to load with ``allow_pickle``, never a bare
``KeyError``/``UnicodeDecodeError``/``BadZipFile``/pandas message without the path); a
header-only ``.csv`` case is dropped with a reason that says so, not ``ZeroDivisionError``.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from vdmadrl.cli import app


def _error_line(res) -> str:
    lines = res.output.strip().splitlines()
    assert res.exit_code == 2, res.output
    assert lines and lines[-1].startswith("error: "), res.output
    assert "Traceback" not in res.output
    return lines[-1]


@pytest.fixture
def sim_copy(data_and_sim, tmp_path) -> tuple[Path, Path]:
    data, sim, _ = data_and_sim
    copy = tmp_path / "sim"
    shutil.copytree(sim, copy)
    forest = next(copy.rglob("forest.npz"))
    return data, forest


def _train(data: Path, sim: Path, out: Path):
    return CliRunner().invoke(app, ["train", "--data", str(data), "--sim", str(sim), "--mode",
                                    "offline", "--preset", "smoke", "--mixer", "vdn",
                                    "--out", str(out), "--set", "offline.n_updates=5"])


def test_a_garbage_forest_names_the_file_and_never_suggests_unsafe_loading(sim_copy, tmp_path):
    """Bytes that are no archive in ``forest.npz``: numpy's own message would say "use
    allow_pickle=True"; the line names the file and says it is not a forest file."""
    data, forest = sim_copy
    forest.write_bytes(b"\x80\x04garbage that numpy takes for a pickle" * 20)
    line = _error_line(_train(data, forest.parents[1], tmp_path / "run"))
    assert line == (f"error: {forest} is not a vdmadrl.flatforest file or is damaged (not a "
                    "NumPy archive of plain arrays)")


def test_half_a_forest_names_the_file(sim_copy, tmp_path):
    """The first half of ``forest.npz``: the line names the file and says it is cut short
    (BadZipFile), with the path."""
    data, forest = sim_copy
    whole = forest.read_bytes()
    forest.write_bytes(whole[: len(whole) // 2])
    line = _error_line(_train(data, forest.parents[1], tmp_path / "run"))
    assert str(forest) in line and "BadZipFile: cut short or not a zip archive" in line, line


@pytest.fixture(scope="module")
def a_run(tmp_path_factory):
    """One finished tiny training run (toy data, 5 offline updates)."""
    from vdmadrl.commands import train_run
    from vdmadrl.config import override, resolve
    from vdmadrl.data.dataset import load_dataset, save_dataset
    from vdmadrl.sim.compare import fit_model
    from vdmadrl.sim.toy import toy_dataset

    root = tmp_path_factory.mktemp("damaged")
    data = save_dataset(toy_dataset(6, 30, seed=2), root / "ds.parquet")
    sim = fit_model(load_dataset(data), "rf", root / "sim", params={"n_estimators": 3},
                    n_levels=5)
    cfg = override(resolve("smoke").train, ["offline.n_updates=5"])
    train_run(data, sim, root / "run", mixer="vdn", mode="offline", seed=0, config=cfg,
              batch_cases=2)
    return root / "run"


@pytest.mark.parametrize(("content", "says"), [
    (b"\xff\xfe\x00\x01 not text", "is damaged or not JSON (not UTF-8 text)"),
    (b'{"mode": "offline", "seed": 0}', "has no field 'learner'"),
    (b"[1, 2, 3]", "a JSON list, not an object"),
    (b'{"learner": 3, "mode": "offline", "seed": 0}', "is damaged or not a run config"),
])
def test_a_damaged_run_config_names_the_file_and_the_field(a_run, tmp_path, content, says):
    """A run's ``config.json`` not UTF-8, without ``learner``, a JSON list, or with a
    ``learner`` of the wrong type: `vdmadrl evaluate --run RUN` ends with one line naming
    ``RUN/config.json`` and the cause (not UnicodeDecodeError, KeyError, AttributeError)."""
    run = tmp_path / "run"
    shutil.copytree(a_run, run)
    (run / "config.json").write_bytes(content)
    res = CliRunner().invoke(app, ["evaluate", "--run", str(run), "--out", str(tmp_path / "ev")])
    line = _error_line(res)
    assert str(run / "config.json") in line and says in line, line


def test_an_empty_clinical_table_names_its_path(tmp_path):
    """A 0-byte ``cases.csv``: `data prepare` says the clinical table at that path is empty
    (pandas alone says "No columns to parse from file", without the path)."""
    (tmp_path / "cases.csv").write_bytes(b"")
    res = CliRunner().invoke(app, ["data", "prepare", "--source", str(tmp_path),
                                   "--out", str(tmp_path / "d.parquet")])
    line = _error_line(res)
    assert line == (f"error: clinical table {tmp_path / 'cases.csv'} is empty (0 bytes or no "
                    "header); write one with the VitalDB /cases columns")


def test_a_header_only_csv_case_is_dropped_with_the_real_reason(tmp_path):
    """A ``.csv`` case file with its header and no record is refused by the reader with
    "holds a header and no records" (the vitaldb package's ZeroDivisionError before), and an
    empty one with "empty file" (`data prepare` drops a case whose reader raises
    :class:`CaseReadError` at ``read``, with the message as the reason)."""
    from vdmadrl.data.vitaldb import CaseReadError, read_case_file

    (tmp_path / "7.csv").write_text("Time,BIS/BIS\n")
    with pytest.raises(CaseReadError, match=r"^case 7: 7\.csv holds a header and no records$"):
        read_case_file(tmp_path / "7.csv", ["BIS/BIS"])
    (tmp_path / "8.csv").write_text("")
    with pytest.raises(CaseReadError, match=r"case 8: 8\.csv: empty file"):
        read_case_file(tmp_path / "8.csv", ["BIS/BIS"])


def test_a_damaged_vitaldb_cache_entry_is_named_and_never_unpickled(tmp_path):
    """A cached VitalDB case (``CACHE/cases/N.npz``) replaced by bytes numpy takes for a
    pickle, or cut in half: a ValueError naming the file, without ``allow_pickle`` advice
    (the online source then downloads the case again)."""
    import numpy as np

    from vdmadrl.data.vitaldb import CaseRecords

    path = tmp_path / "5.npz"
    CaseRecords(5, {"BIS/BIS": (np.arange(3.0), np.ones(3))}, {"BIS/BIS": ""}, 3.0).to_npz(path)
    assert CaseRecords.from_npz(path).caseid == 5
    whole = path.read_bytes()
    for bad in (b"\x80\x04" + b"x" * 50, whole[: len(whole) // 2]):
        path.write_bytes(bad)
        with pytest.raises(ValueError, match=rf"^{path} is not a cached VitalDB case or is "
                                             r"damaged") as info:
            CaseRecords.from_npz(path)
        assert "allow_pickle" not in str(info.value)
