"""The experiments' results folders: another budget, model set or preset is refused in one line
before any work, so committed results are never replaced and the report never mixes presets."""

import importlib
import json
import pathlib
import shutil
from unittest import mock

import pytest

from experiments import output, registry, reproduce, retrain_spread

RESULTS = pathlib.Path(__file__).resolve().parents[2] / "results"
MAKE_REPRODUCE = ["--per-category", "8", "--eval-points", "1024"]  # the Makefile's REPRO_ARGS


class _Worked(Exception):
    """Raised where an experiment would begin its work."""


def _committed_argv(name):
    if name == "retrain_spread":
        return MAKE_REPRODUCE
    return reproduce.experiment_argv(reproduce.build_args(MAKE_REPRODUCE), name)


@pytest.mark.parametrize("name", [*reproduce.EXPERIMENTS, "retrain_spread"])
def test_the_committed_results_record_the_budget_that_regenerates_them(name):
    module = importlib.import_module(f"experiments.{name}")
    settings = registry.settings(module.build_args(_committed_argv(name)))
    output.check_settings(RESULTS / name, settings)  # make reproduce may write them in place
    held = json.loads((RESULTS / name / output.SETTINGS).read_text())
    assert held["config"] == "cpu" and held["per_category"] == 8


def _copy(tmp_path, name):
    shutil.copytree(RESULTS / name, tmp_path / name)
    return {p.name: p.read_bytes() for p in (tmp_path / name).iterdir()}


@pytest.mark.parametrize(
    "name, argv, key",
    [
        (
            "masking_sweep",
            ["--models", "ned,dpcg", "--per-category", "1", "--eval-points", "256"],
            "eval_points",
        ),
        (
            "ablation",
            ["--config", "tiny", "--per-category", "1", "--eval-points", "128", "--epochs", "1"],
            "config",
        ),
        ("categories", ["--per-category", "8"], "eval_points"),
    ],
)
def test_another_budget_is_refused_before_any_work(tmp_path, capsys, name, argv, key):
    before = _copy(tmp_path, name)
    module = importlib.import_module(f"experiments.{name}")
    with mock.patch.object(registry, "runs_from", side_effect=_Worked):
        with pytest.raises(SystemExit) as e:
            module.main([*argv, "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1
    assert f"{key} is" in err and "another --out" in err
    assert {p.name: p.read_bytes() for p in (tmp_path / name).iterdir()} == before


def test_the_same_settings_write_in_place_and_record_them(tmp_path):
    settings = {"config": "tiny", "per_category": 1}
    out = output.out_dir("x", tmp_path, settings)
    output.write_results(out, "X", {}, {"v": 1}, settings=settings)
    assert output.out_dir("x", tmp_path, dict(settings)) == out
    assert json.loads((out / output.SETTINGS).read_text()) == settings
    with pytest.raises(ValueError, match="per_category is 1 there, 2 here"):
        output.out_dir("x", tmp_path, {"config": "tiny", "per_category": 2})


def test_results_without_settings_are_not_replaced(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "results.json").write_text("{}")
    with pytest.raises(ValueError, match="record no settings.*another --out"):
        output.out_dir("x", tmp_path, {"config": "cpu"})


def test_one_results_folder_holds_one_preset(tmp_path):
    out = output.out_dir("a", tmp_path, {"config": "cpu"})
    output.write_results(out, "A", {}, {}, settings={"config": "cpu"})
    with pytest.raises(ValueError, match="holds results of preset 'cpu', this run is 'tiny'"):
        output.out_dir("b", tmp_path, {"config": "tiny"})
    output.out_dir("b", tmp_path, {"config": "cpu"})


@pytest.mark.parametrize(
    "name, argv",
    [
        ("masking_sweep", ["--per-category", "0"]),
        ("masking_sweep", ["--eval-points", "0"]),
        ("masking_sweep", ["--eval-points", "-5"]),
        ("ablation", ["--epochs", "0"]),
        ("ablation", ["--epochs", "-1"]),
        ("reproduce", ["--epochs", "0"]),  # was dropped as falsy: the preset's epochs ran
        ("reproduce", ["--epochs", "-2"]),  # was passed on to the ablation, after the others
        ("classification", ["--classifier-steps", "0"]),
        ("classification", ["--classifier-steps", "-3"]),
        ("model_quality", ["--per-category", "0"]),
        ("model_quality", ["--eval-points", "-1"]),
        ("recipe_study", ["--n-val", "0"]),
        ("recipe_study", ["--eval-points", "0"]),
        ("kitti_registration", ["--icp-iters", "0"]),
        ("cost_curve", ["--cores", "0"]),
    ],
)
def test_counts_below_one_are_refused_when_parsed(name, argv, capsys):
    module = importlib.import_module(f"experiments.{name}")
    with (
        mock.patch.object(registry, "runs_from", side_effect=_Worked),
        mock.patch.object(module, "run", side_effect=_Worked),
    ):
        with pytest.raises(SystemExit) as e:
            module.main(argv)
    line = capsys.readouterr().err.splitlines()[-1]
    assert e.value.code == 2 and argv[0] in line and "at least 1" in line, line


def test_no_train_names_the_command_that_writes_the_missing_gan(tmp_path):
    runs = registry.Runs(preset="cpu", root=tmp_path)
    with mock.patch.object(registry, "ensure_ed", return_value=tmp_path / "ed-cpu"):
        with pytest.raises(FileNotFoundError) as e:
            registry.ensure_gan(runs, "none", 128, train_missing=False)
    msg = str(e.value)
    want = (
        "python -m dpcgjax.train.gan --config cpu --feature-loss none --ed-workdir "
        f"{tmp_path / 'ed-cpu'} --workdir {tmp_path / 'gan-cpu-none-d128'}"
    )
    assert want in msg and "make train-gan" not in msg
    with mock.patch.object(registry, "ensure_ed", return_value=tmp_path / "ed-cpu"):
        with pytest.raises(FileNotFoundError, match="without --no-train"):
            registry.ensure_gan(runs, seed=3, train_missing=False)


def test_retrain_spread_settings_hold_its_seeds():
    assert registry.settings(retrain_spread.build_args(["--gan-seeds", "1,2"]))["gan_seeds"] == [
        1,
        2,
    ]
