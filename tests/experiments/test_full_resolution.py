"""The full-resolution experiment end to end on the `tiny` preset: the tables' completions
scored with the certified EMD of every point, resumed, and rendered into the report."""

import json
import pathlib
from types import SimpleNamespace

import pytest

from dpcgjax.evaluation import EvalConfig, complete_items, evaluate, masked_inputs
from experiments import (
    ablation,
    findings,
    full_resolution,
    kitti_registration,
    paper,
    registry,
    report,
    reproduce,
)
from tests.experiments.tables import EVAL_POINTS, table_row
from tests.helpers import lsa_emd


def test_full_resolution_scores_the_tables_completions_and_resumes(env):
    """Each row holds the table's own subset EMD of the same completion, and certified bounds
    that bracket scipy's exact assignment of the pair it scored (the tiny model's 128 points
    against a seeded 128 of the truth's); an interrupted run goes on without re-scoring, and
    rows of other completions are refused. A retrained variant of Tables V-VI is scored
    beside them."""
    argv = env.argv("full") + ["--conditions", "depth,mask80", "--variants", "none-d32"]
    results = full_resolution.run(full_resolution.build_args(argv))
    partials, completes, labels = registry.test_items(env.runs.data_root())
    table_i = {}
    for model in ("ned", "dpcg"):
        s = results["depth"][model]
        assert s["complete"] and s["points"] == [EVAL_POINTS]
        # Table I's per-category means (`experiments.categories` calls `evaluate` so), from the
        # same completions and subsets
        predict, n_input = registry.predictor(env.runs, model, train_missing=False)
        ecfg = EvalConfig(n_input=n_input, eval_points=EVAL_POINTS, batch_size=8)
        table_i[model] = evaluate(predict, partials, completes, labels, ecfg)
        for cat, v in table_i[model]["per_category"].items():
            assert s["subset"][cat] == pytest.approx(v["emd_x10"], rel=1e-6)
    assert results["mask80"]["none-d32"]["complete"] and "none-d32" in results["depth"]
    # the certified bounds bracket scipy's exact assignment of the pair each row scored
    path = env.tmp / "full" / "full_resolution" / "rows" / "mask80.jsonl"
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    predict, _ = registry.predictor(env.runs, "dpcg", train_missing=False)
    dense, _ = complete_items(predict, masked_inputs(completes, 0.8), ecfg)
    for r in (r for r in rows if r["model"] == "dpcg"):
        exact = 10.0 * lsa_emd(
            *full_resolution.equal_sizes(dense[r["item"]], completes[r["item"]], 0, r["item"])
        )
        assert r["full_lower"] <= exact * (1 + 1e-5) and exact <= r["full_upper"] * (1 + 1e-5)
    # drop the last row, mark the first: only the dropped one is scored again
    rows[0]["seconds"] = -1.0
    path.write_text("".join(json.dumps(r) + "\n" for r in rows[:-1]))
    only = full_resolution.run(
        full_resolution.build_args(
            env.argv("full") + ["--conditions", "mask80", "--variants", "none-d32"]
        )
    )
    assert set(only) == {"depth", "mask80"}  # the other condition's rows are still summarised
    again = [json.loads(line) for line in path.read_text().splitlines()]
    assert len(again) == len(rows) and again[0]["seconds"] == -1.0
    assert again[-1]["full_upper"] == pytest.approx(rows[-1]["full_upper"], rel=1e-5)
    # the report puts the full-cloud rows beside the paper's values, with their claims
    found = findings.load_results(env.tmp / "full") | {"categories": {"results": table_i}}
    text, verdicts = report.report(found, "tiny")
    for model, label in (("ned", "N-DPC, full clouds"), ("dpcg", "DPCG-Net (ours), full clouds")):
        row, full = table_row(text, label), results["depth"][model]["full"]  # Table I's row
        assert {c: ours for c, (ours, _) in row.items()} == {
            c: pytest.approx(v, abs=5e-4) for c, v in full.items()
        }
        assert row["chair"][1] == paper.PAPER["I"][model]["chair"]  # beside the paper's
    assert "on the full clouds |" in text and {"I@full", "V@full"} <= set(verdicts)
    assert f"certified EMD of all {EVAL_POINTS} points" in text
    again[0]["fingerprint"][0] += 0.01
    path.write_text("".join(json.dumps(r) + "\n" for r in again))
    with pytest.raises(SystemExit, match="another completion"):
        full_resolution.run(full_resolution.build_args(argv))


def test_full_resolution_scores_table_iv_fidelity(env):
    """The kitti condition scores the completions of Table IV's fidelity: its rows' subsets
    are kitti_registration's own figure, the bounds bracket scipy's exact assignment, and the
    report writes the fidelity on the full clouds under Table IV."""
    argv = env.argv("full_kitti") + ["--conditions", "kitti", "--kitti", str(env.kitti)]
    results = full_resolution.run(full_resolution.build_args(argv + ["--variants", ""]))
    tracklets = kitti_registration.load_tracklets(env.kitti)
    items = kitti_registration.fidelity_items(tracklets)
    partials_n, completes, _ = items
    rows = full_resolution.read_rows(
        env.tmp / "full_kitti" / "full_resolution" / "rows" / "kitti.jsonl"
    )
    assert {r["model"] for r in rows} == {"ned", "dpcg"} and len(rows) == 2 * len(completes)
    for model in ("ned", "dpcg"):
        s = results["kitti"][model]
        assert s["complete"] and list(s["full"]) == ["car", "mean"]
        predict, n_input = registry.predictor(env.runs, model, train_missing=False)
        scoring = SimpleNamespace(eval_points=EVAL_POINTS, seed=0)
        fidelity = kitti_registration._fidelity(predict, n_input, items, scoring)
        assert s["subset"]["mean"] == pytest.approx(fidelity["emd_x10"], rel=1e-6)
    ecfg = EvalConfig(n_input=n_input, eval_points=EVAL_POINTS, batch_size=8)
    dense, _ = complete_items(predict, partials_n, ecfg)
    for r in (r for r in rows if r["model"] == "dpcg"):
        pair = full_resolution.equal_sizes(dense[r["item"]], completes[r["item"]], 0, r["item"])
        exact = 10.0 * lsa_emd(*pair)
        assert r["full_lower"] <= exact * (1 + 1e-5) and exact <= r["full_upper"] * (1 + 1e-5)
    found = {
        "full_resolution": json.loads(
            (env.tmp / "full_kitti" / "full_resolution" / "results.json").read_text()
        )
    }
    assert findings.ours_full(found)["IV"] == pytest.approx(
        {m: results["kitti"][m]["full"]["mean"] for m in ("ned", "dpcg")}
    )
    line = report.fidelity_line(findings.ours_full(found)["IV"], {"dpcg": {"emd_x10": 0.5}})
    assert (
        line.startswith("The completion fidelity on the full clouds") and "(subsets 0.500)" in line
    )


def test_full_resolution_options_are_checked():
    assert full_resolution.condition_ratio("depth") is None
    assert full_resolution.condition_ratio("mask80") == 0.8
    with pytest.raises(ValueError, match="maskNN"):
        full_resolution.condition_ratio("mask100")
    assert full_resolution.build_args([]).variants == ["none-d128", "l2-d128", "l1-d64", "l1-d256"]
    assert full_resolution.parse_variant("l2-d64") == ("l2", 64)
    assert full_resolution.run_of("dpcg", 128) == ("l1", 128)
    assert full_resolution.model_of("l1", 128, 128) == "dpcg"
    assert full_resolution.model_of("l1", 64, 128) == "l1-d64"
    assert full_resolution.label("l1-d256") == "DPCG-Net (L1 feature loss, d=256)"
    for bad in (
        ["--conditions", "depth,masked"],
        ["--models", "pcn"],
        ["--variants", "l3-d128"],
        ["--variants", "l1-d48"],
    ):
        with pytest.raises(SystemExit):
            full_resolution.build_args(bad)
    args = reproduce.build_args(["--models", "fc,ned,dpcg", "--ratios", "0.3,0.8"])
    argv = reproduce.full_argv(args)
    assert argv[argv.index("--models") + 1] == "ned,dpcg"
    assert argv[argv.index("--conditions") + 1] == "depth,mask30,mask80,kitti"
    assert argv[argv.index("--variants") + 1] == "none-d128,l2-d128,l1-d64,l1-d256"
    args = reproduce.build_args(["--losses", "none,l1", "--chunks", "64,128"])
    assert reproduce.full_variants(args) == "none-d128,l1-d64"
    assert reproduce.full_variants(reproduce.build_args(["--epochs", "3"])) == ""


def _full_row(model: str, category: str, v: float) -> dict:
    """A full_resolution row of one pair whose certified EMD x10 is v."""
    return dict(
        model=model,
        category=category,
        points=16384,
        full_lower=0.99 * v,
        full_upper=v,
        sub1024=1.2 * v,
        sub2048=1.1 * v,
        cpu_seconds=20.0,
    )


def test_full_resolution_tables_show_a_condition_still_being_scored():
    rows = [_full_row("ned", c, v) for c, v in (("chair", 1.0), ("car", 0.5), ("lamp", 2.0))]
    rows += [_full_row("dpcg", "chair", 0.8)]
    s = full_resolution.summary(rows, n_items=3, eval_points=1024)
    assert s["ned"]["complete"] and not s["dpcg"]["complete"]
    assert s["ned"]["full"]["mean"] == pytest.approx(3.5 / 3)  # the mean of category means
    md = full_resolution.tables({"mask80": s}, 1024)["mask80: EMD x10"]
    row = table_row(md, "DPCG-Net (ours) (1 shapes), full")
    assert row == {"chair": 0.8, "car": None, "lamp": None, "mean": 0.8}
    assert (
        not findings.ours_full({"full_resolution": {"conditions": {"mask80": s}}})
        .get("III", {})
        .get("dpcg@full")
    )


def test_report_puts_the_variants_full_cloud_rows_in_tables_v_and_vi():
    """Tables V and VI get one full-cloud row per input once every variant's shapes are in, and
    claims (d) and (e) are judged on them too."""

    # depth: L1 (dpcg) best in both tables; mask80: L2 beats it, d=64 beats it
    values = {
        "depth": {
            "dpcg": 0.70,
            "none-d128": 0.80,
            "l2-d128": 0.75,
            "l1-d64": 0.72,
            "l1-d256": 0.71,
        },
        "mask80": {
            "dpcg": 0.90,
            "none-d128": 1.00,
            "l2-d128": 0.85,
            "l1-d64": 0.88,
            "l1-d256": 0.95,
        },
    }
    conditions = {
        cond: full_resolution.summary(
            [_full_row(m, c, v) for m, v in by.items() for c in ("chair", "car")], 2, 1024
        )
        for cond, by in values.items()
    }
    ablation_json = pathlib.Path(__file__).resolve().parents[2] / "results/ablation/results.json"
    found = {
        "ablation": json.loads(ablation_json.read_text()),
        "full_resolution": {"default_chunk": 128, "eval_points": 1024, "conditions": conditions},
    }
    assert list(conditions["depth"]) == ["dpcg", "none-d128", "l1-d64", "l1-d256", "l2-d128"]
    full = findings.ours_full(found)
    assert full["V"]["depth@full"] == pytest.approx({"l1": 0.70, "none": 0.80, "l2": 0.75})
    assert full["VI"]["mask80@full"] == pytest.approx({128: 0.90, 64: 0.88, 256: 0.95})
    assert "I" not in full or "none-d128@full" not in full["I"]
    # a row waits for every column of its table
    del conditions["depth"]["l2-d128"]
    assert "depth@full" not in findings.ours_full(found)["V"]
    assert "depth@full" in findings.ours_full(found)["VI"]
    conditions["depth"] = full_resolution.summary(
        [_full_row(m, c, v) for m, v in values["depth"].items() for c in ("chair", "car")], 2, 1024
    )
    default = found["ablation"]["results"]["l1-d128"]
    found["retrain_spread"] = {
        "seeds": [0, 1],
        "results": {
            "0": {"depth": default["depth"], "mask80": default["mask80"]},
            "1": {"depth": 1.01 * default["depth"], "mask80": 1.03 * default["mask80"]},
        },
    }
    text, verdicts = report.report(found, "cpu")
    depth_v = paper.PAPER["V"]["depth"]
    assert table_row(text, "Depth, full clouds") == {
        ablation.LOSS_COLUMN[loss]: (pytest.approx(values["depth"][m]), depth_v[loss])
        for loss, m in (("none", "none-d128"), ("l1", "dpcg"), ("l2", "l2-d128"))
    }
    spread = "moves by 1.00 % on depth and 3.00 % at 80 % missing"
    assert text.count(spread) == 2  # under Table V and under Table VI
    found["retrain_spread"]["results"]["0"]["depth"] *= 1.01  # another default run: no yardstick
    assert report.spread_line(found) is None
    found["retrain_spread"] = None
    assert verdicts["V@full"][0] == verdicts["VI@full"][0] == "partly holds"
    assert "d=64 0.8800" in verdicts["VI@full"][1]
    # the committed ablation scored other retrains (its subsets are not 1.2x these rows')
    committed = found["ablation"]["results"]["none-d128"]["depth"]
    assert f"No, depth: 0.9600 against {committed:.4f}" in report.retrain_line(found, "V")
    assert "d=64" not in report.retrain_line(found, "V")
    for v in found["ablation"]["results"].values():
        for cond in ("depth", "mask80"):
            key = full_resolution.model_of(v["feature_loss"], v["chunk"], 128)
            v[cond] = conditions[cond][key]["subset"]["mean"]
    assert report.retrain_line(found, "V") is None and report.retrain_line(found, "VI") is None
