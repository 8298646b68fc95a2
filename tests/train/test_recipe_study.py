"""experiments.recipe_study: variants trained for one wall budget, scored on one validation set."""

import dataclasses
import json

import numpy as np
import pytest

from dpcgjax import config as C
from experiments import recipe_study as rs


def test_variants_change_what_they_say_and_run_until_the_time_limit():
    base = C.preset("cpu-long")[0]
    lr3 = rs.study_config(base, "lr-x3", scratch=False)
    assert lr3.lr == pytest.approx(3 * base.lr) and lr3.init_from == base.init_from
    assert lr3.num_steps > 10**6 and lr3.warmup_steps == rs.WARMUP_STEPS
    assert rs.study_config(base, "batch-half", scratch=True).batch_size == base.batch_size // 2
    assert rs.study_config(base, "base", scratch=True).init_from is None
    alpha = rs.study_config(base, "alpha-paper", scratch=False)
    assert alpha.alpha_values[0] == 0.01 and len(alpha.alpha_boundaries) == 3
    alpha4 = rs.study_config(base, "alpha-x4", scratch=False)
    assert alpha4.alpha_values == tuple(4 * a for a in base.alpha_values)
    assert alpha4.alpha_boundaries == base.alpha_boundaries
    with pytest.raises(ValueError, match="--scratch"):
        rs.study_config(dataclasses.replace(base, init_from=None), "base", scratch=False)


def test_bad_variants_are_refused_in_one_line():
    with pytest.raises(ValueError, match="unknown"):
        rs.parse_variants("base,nope", scratch=False)
    with pytest.raises(ValueError, match="from scratch"):
        rs.parse_variants("paper-widths", scratch=False)
    assert rs.parse_variants("paper-widths,base", scratch=True) == ["paper-widths", "base"]
    with pytest.raises(SystemExit):
        rs.build_args(["--minutes", "0"])
    with pytest.raises(SystemExit):
        rs.build_args(["--lr", "-1e-4"])


def test_study_trains_each_variant_once_and_scores_it(tmp_path, tiny_root):
    argv = ["--config", "tiny", "--data", str(tiny_root), "--minutes", "0.0005", "--scratch"]
    argv += ["--variants", "base,lr-x3", "--n-val", "4", "--eval-points", "64", "--lr", "2e-4"]
    argv += ["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]
    first = rs.run(rs.build_args(argv))
    assert list(first) == ["base", "lr-x3"]
    for row in first.values():
        assert row["steps"] >= 1 and np.isfinite(row["emd_x10"]) and row["cd_l1_x1e3"] > 0
    runs = tmp_path / "runs" / "recipe-scratch"
    lrs = {n: json.loads((runs / n / "config.json").read_text())["lr"] for n in first}
    assert lrs["base"] == pytest.approx(2e-4) and lrs["lr-x3"] == pytest.approx(6e-4)
    table = (tmp_path / "out" / "recipe_study-scratch" / "table.md").read_text()
    assert "| lr-x3 | learning rate x3 |" in table
    # each variant against the first on the same shapes
    base, lr3 = first["base"], first["lr-x3"]
    assert base["labels"] == lr3["labels"]
    assert len(base["per_shape"]["cd_l1_x1e3"]) == len(base["labels"]) == 3
    assert f"| {rs.paired_cells(lr3, base)[1]} |" in table
    # a second call scores the finished variants without training them again
    log = (runs / "base" / "metrics.jsonl").read_text()
    again = rs.run(rs.build_args(argv))
    assert again == first and (runs / "base" / "metrics.jsonl").read_text() == log


def test_grid_variant_trains_on_a_subset_of_the_folding_grid():
    base = C.preset("cpu-long")[0]
    assert rs.study_config(base, "grid-4", scratch=False).train_grid == 4
    with pytest.raises(ValueError, match="train_grid must be in"):
        dataclasses.replace(base, train_grid=17)
    model = dataclasses.replace(base.model, decoder="fc")
    with pytest.raises(ValueError, match="folding-grid decoder"):
        dataclasses.replace(base, model=model, train_grid=4)


def test_per_shape_scores_agree_with_the_validation_figures(tiny_root):
    from dpcgjax.data.pcn import load_packed
    from dpcgjax.evaluation import evaluate
    from dpcgjax.train.ed import eval_config, predictor, resolve_data, validation_items
    from dpcgjax.train.states import create_train_state
    from experiments.learning_curve import validation_shapes

    cfg = dataclasses.replace(
        C.preset("tiny")[0], data=C.DataConfig(root=str(tiny_root), n_input=128), n_val=4
    )
    cfg = dataclasses.replace(cfg, eval_points=64)
    import jax

    params = create_train_state(cfg, jax.random.key(0)).params
    # the trainers' validation protocol, through evaluate
    items = validation_items(load_packed(resolve_data(cfg), "val"), cfg.n_val, cfg.seed)
    means = evaluate(predictor(params, cfg.model), *items, eval_config(cfg))
    shapes = validation_shapes(params, cfg.model, cfg)
    for key in ("emd_x10", "cd_l1_x1e3"):
        assert shapes[key] == pytest.approx(means[key], rel=1e-6)
        assert len(shapes["per_shape"][key]) == len(shapes["labels"]) == 3


def test_width_variants_keep_the_matmul_precision_and_start_from_scratch():
    base = C.preset("cpu-fast")[0]
    wide = rs.study_config(base, "paper-widths", scratch=True)
    assert wide.model.local_mlp == C.preset("paper")[0].model.local_mlp
    assert wide.model.matmul_dtype == base.model.matmul_dtype == "bfloat16"
    assert rs.study_config(base, "coarse-wide", scratch=True).model.coarse_mlp == (2048, 2048)
    with pytest.raises(ValueError, match="from scratch"):
        rs.parse_variants("base,mid-widths", scratch=False)
    args = rs.build_args(["--matmul-dtype", "float32"])
    assert args.matmul_dtype == "float32"


def test_paired_cells_are_the_stratified_mean_and_error_of_the_differences():
    ref = {"labels": [0, 0, 1, 1], "per_shape": {"emd_x10": [1.0] * 4, "cd_l1_x1e3": [1, 2, 3, 4]}}
    row = {"labels": [0, 0, 1, 1], "per_shape": {"emd_x10": [1.0] * 4, "cd_l1_x1e3": [2, 2, 5, 4]}}
    # differences [1, 0 | 2, 0]: category means 0.5 and 1.0, variances 0.5 and 2 over 2 shapes
    se = (0.5 / 2 + 2 / 2) ** 0.5 / 2
    assert rs.paired_cells(row, ref) == ["+0.0000 ± 0.0000", f"+0.75 ± {se:.2f}"]
    assert rs.paired_cells(ref, ref) == ["-", "-"]


def test_masked_scores_are_the_masking_tests_inputs_through_evaluate(tiny_root):
    from dpcgjax.data.pcn import load_packed
    from dpcgjax.evaluation import evaluate, masked_inputs
    from dpcgjax.train.ed import eval_config, predictor, resolve_data, validation_items
    from dpcgjax.train.states import create_train_state
    from experiments.learning_curve import validation_shapes

    cfg = dataclasses.replace(
        C.preset("tiny")[0], data=C.DataConfig(root=str(tiny_root), n_input=128), n_val=4
    )
    cfg = dataclasses.replace(cfg, eval_points=64)
    import jax

    params = create_train_state(cfg, jax.random.key(0)).params
    _, completes, labels = validation_items(
        load_packed(resolve_data(cfg), "val"), cfg.n_val, cfg.seed
    )
    partials = masked_inputs(completes, 0.8, seed=cfg.seed)
    means = evaluate(predictor(params, cfg.model), partials, completes, labels, eval_config(cfg))
    masked = validation_shapes(params, cfg.model, cfg, mask_ratio=0.8)
    depth = validation_shapes(params, cfg.model, cfg)
    for key in ("emd_x10", "cd_l1_x1e3"):
        assert masked[key] == pytest.approx(means[key], rel=1e-6)
        assert masked[key] != depth[key]


def test_mask_variant_masks_a_quarter_and_changes_nothing_else():
    base = C.preset("cpu-fast")[0]
    cfg = rs.study_config(base, "mask-aug", scratch=False)
    assert cfg.augment.mask_prob == 0.25 and base.augment.mask_prob == 0.0
    same = dataclasses.replace(cfg.augment, mask_prob=0.0)
    assert same == base.augment
    assert rs.build_args(["--masked", "0.8"]).masked == 0.8
    with pytest.raises(SystemExit):
        rs.build_args(["--masked", "1.5"])
