"""The tables' training budget without training: the `tables` preset's one recipe for every
encoder-decoder, the flattening rule, the loop's wall time from its log, the job list of
`experiments.train_all` and where a preset's results go."""

import json

import pytest

from dpcgjax import config as C
from dpcgjax.exits import Interrupted
from dpcgjax.train.states import selection_score
from experiments import curves, output, registry, reproduce, train_all

DECODERS = ("ndpc", "fc", "folding", "topnet", "pcn")


def test_tables_preset_trains_every_decoder_on_one_recipe_from_scratch():
    runs = registry.Runs(preset="tables")
    cfgs = {d: runs.ed_config(d) for d in DECODERS}
    shared = ("batch_size", "num_steps", "lr", "lr_kind", "warmup_steps", "lr_min", "ema_decay")
    shared += ("alpha_boundaries", "alpha_values", "augment", "data", "init_from", "seed")
    for field in shared:
        assert len({repr(getattr(c, field)) for c in cfgs.values()}) == 1, field
    ned = cfgs["ndpc"]
    # its GAN is the paper's method: eq. 6 alone, depth views, a plain G
    gan = C.preset("tables")[1]
    assert (gan.mask_frac, gan.residual, gan.coarse_weight) == (0.0, False, 0.0)
    assert C.preset("paper")[1].residual is False and C.preset("cpu-fast")[1].residual is True
    assert ned.num_steps * ned.batch_size >= 20_000
    assert ned.init_from is None and ned.start_step == 0 and ned.augment.enabled
    assert ned.lr_kind == "cosine" and ned.ema_decay == 0.998 and ned.batch_size == 16
    assert {c.model.matmul_dtype for c in cfgs.values()} == {"bfloat16"}
    # the paper's ramp 0.01 -> 0.1 -> 0.5 -> 1 at 10k / 20k / 50k of its 60k steps
    assert ned.alpha_values == (0.01, 0.1, 0.5, 1.0)
    fractions = [b / ned.num_steps for b in ned.alpha_boundaries]
    assert fractions == pytest.approx([10 / 60, 20 / 60, 50 / 60], abs=1 / ned.num_steps)
    # the folding-offset subset only where a decoder folds a grid per coarse point
    assert {d: c.train_grid for d, c in cfgs.items()} == {
        "ndpc": 4, "pcn": 4, "fc": None, "folding": None, "topnet": None
    }  # fmt: skip
    # the cpu widths; the cpu preset itself as the committed tables trained it
    cpu = C.preset("cpu")[0]
    assert dataclasses_equal(ned.model, cpu.model, but=("matmul_dtype",))
    assert (cpu.num_steps, cpu.batch_size, cpu.lr, cpu.train_grid) == (500, 8, 3e-4, None)
    assert runs.ed_config("fc").model.decoder == "fc" and not cfgs["pcn"].model.attention


def dataclasses_equal(a, b, but=()) -> bool:
    da, db = C.to_dict(a), C.to_dict(b)
    return {k: v for k, v in da.items() if k not in but} == {
        k: v for k, v in db.items() if k not in but
    }


def test_flattening_rule_compares_the_eval_at_80_percent_with_the_last():
    curve = [(100, 1.0), (200, 0.8), (300, 0.7), (400, 0.6), (500, 0.59)]
    f = curves.flattening(curve, 500)
    assert (f["from_step"], f["to_step"]) == (400, 500)
    assert f["improvement"] == pytest.approx(0.01 / 0.6) and f["flat"]
    f = curves.flattening(curve[:4] + [(500, 0.57)], 500)
    assert f["improvement"] == pytest.approx(0.05) and not f["flat"]
    # no evaluation at or before 80 %: the first one; a worse end counts as flat
    f = curves.flattening([(450, 0.5), (500, 0.6)], 500)
    assert f["from_step"] == 450 and f["improvement"] < 0 and f["flat"]
    with pytest.raises(ValueError, match="no validation row"):
        curves.flattening([], 500)


def test_loop_seconds_adds_each_rows_interval():
    rows = [
        {"split": "train", "step": 10, "samples_per_s": 4.0},  # 10 steps x 8 / 4 = 20 s
        {"split": "val", "step": 10, "emd_x10": 1.0},
        {"split": "train", "step": 20, "samples_per_s": 8.0},  # 10 s
        {"split": "train", "step": 25, "samples_per_s": 10.0},  # 5 x 8 / 10 = 4 s
    ]
    assert curves.loop_seconds(rows, 8) == pytest.approx(34.0)
    assert selection_score({"emd_x10": 0.9, "ema_emd_x10": 0.8}) == 0.8
    assert selection_score({"emd_x10": 0.9}) == 0.9


def test_recipe_sentence_reads_the_runs_config():
    cfg = json.loads(C.dumps(registry.Runs(preset="tables").ed_config("ndpc")))
    text = curves.recipe(cfg)
    for part in ("batch 16", "1250 steps", "warm-up 50 steps then cosine 0.0003", "EMA 0.998"):
        assert part in text
    assert "0.01 to step 208, 0.1 to step 416, 0.5 to step 1041, 1" in text
    assert "bfloat16 matmuls" in text and "4 of the 16 folding offsets" in text
    assert "augmentation on" in text and "from scratch" in text


def test_the_matmul_precision_is_a_compute_setting_of_every_run(tmp_path):
    argv = ["--runs", str(tmp_path), "--matmul-dtype", "float32"]
    runs = registry.runs_from(train_all.build_args(argv))
    assert runs.matmul_dtype == "float32"
    preset = registry.Runs(preset="tables")
    for d in DECODERS:
        cfg, ref = runs.ed_config(d), preset.ed_config(d)
        assert cfg.model.matmul_dtype == "float32" and ref.model.matmul_dtype == "bfloat16"
        assert dataclasses_equal(cfg.model, ref.model, but=("matmul_dtype",))
        assert cfg.train_grid == ref.train_grid and runs.ed_dir(d) == tmp_path / ref_dir(d)
    assert registry.runs_from(train_all.build_args(argv[:2])).matmul_dtype is None


def ref_dir(decoder: str) -> str:
    return "ed-tables" if decoder == "ndpc" else f"ed-tables-{decoder}"


def test_train_all_lists_every_run_of_the_tables_in_order(tmp_path):
    runs = registry.Runs(preset="tables", root=tmp_path)
    jobs = train_all.jobs(runs)
    assert [j.name for j in jobs] == [
        "ed-ned", "ed-fc", "ed-folding", "ed-topnet", "ed-pcn",
        "gan-l1-d128", "gan-none-d128", "gan-l2-d128", "gan-l1-d64", "gan-l1-d256",
        "classifier",
    ]  # fmt: skip
    assert jobs[0].workdir == runs.ed_dir() and jobs[1].workdir == runs.ed_dir("fc")
    assert jobs[5].workdir == runs.gan_dir() and jobs[6].workdir == runs.gan_dir("none", 128)
    assert jobs[-1].workdir == tmp_path / "classifier-tables"
    assert [j.name for j in train_all.select(jobs, "gan-l1-d64,ed")][:5] == [
        j.name for j in jobs[:5]
    ]
    with pytest.raises(ValueError, match="unknown job"):
        train_all.select(jobs, "ed-bogus")
    assert {train_all.status(j) for j in jobs} == {"missing"}


def test_train_all_stops_on_a_signal_and_names_the_job(tmp_path, monkeypatch, capsys):
    def stopped(runs, decoder="ndpc", train_missing=True):
        raise Interrupted(7, 15)

    monkeypatch.setattr(registry, "ensure_ed", stopped)
    args = train_all.build_args(["--config", "tables", "--runs", str(tmp_path), "--jobs", "ed"])
    with pytest.raises(SystemExit) as e:
        train_all.run(args)
    assert e.value.code == 128 + 15
    assert "interrupted in ed-ned (step 7 saved" in capsys.readouterr().err


def test_results_of_another_preset_go_to_their_own_folder(tmp_path):
    assert reproduce.build_args([]).out == "results"
    assert reproduce.build_args(["--config", "tables"]).out == "results/tables"
    assert reproduce.build_args(["--config", "tables", "--out", "x"]).out == "x"
    held = tmp_path / "categories"
    held.mkdir()
    (held / output.SETTINGS).write_text(json.dumps({"config": "cpu"}))
    output.check_preset(tmp_path, "cpu")
    args = reproduce.build_args(["--config", "tables", "--out", str(tmp_path), "--report-only"])
    with pytest.raises(ValueError, match="holds results of preset 'cpu'"):
        reproduce.run(args)
    assert not (tmp_path / "REPORT.md").exists()


def test_plan_leaves_out_each_rounds_compiling_row_and_adds_up_the_estimate():
    from experiments import plan

    rows = [
        {"split": "train", "step": 10, "samples_per_s": 0.5},  # compiling
        {"split": "train", "step": 20, "samples_per_s": 2.0},
        {"split": "val", "step": 20, "emd_x10": 1.0},
        {"split": "train", "step": 30, "samples_per_s": 0.7},  # the resumed round compiling
        {"split": "train", "step": 40, "samples_per_s": 3.0},
    ]
    assert plan.train_rates(rows, 0) == [2.0, 0.7, 3.0]
    assert plan.train_rates(rows, 20) == [3.0]
    cfg = C.preset("tables")[0]
    res = {
        "ed": {"ned": {"samples_per_s": 4.0, "validation_s": 30.0}},
        "gan": {"s_per_view": 0.01, "pairs_per_s": 400.0, "views": 4096, "epochs": 120},
    }
    est = plan.estimate(res, cfg, n_gans=5, extra_min=60)
    # 20,000 samples at 4/s, and 10 validations of raw and EMA at 30 s
    assert est["ed_h"]["ned"] == pytest.approx((20_000 / 4 + 20 * 30) / 3600)
    assert est["gan_h"] == pytest.approx((40.96 + 120 * 4096 / 400) / 3600)
    assert est["total_h"] == pytest.approx(est["ed_h"]["ned"] + 5 * est["gan_h"] + 1)
