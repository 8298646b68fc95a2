"""The paper's experiments end to end on the `tiny` preset: a real tiny synthetic build (3 models
in each of airplane, car, chair: one test model each), a real tiny KITTI-format set, and tiny
ED/GAN runs trained once per session and shared by every experiment."""

import dataclasses
import json
import pathlib
import shutil
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dpcgjax.evaluation import EvalConfig, complete_items, evaluate, masked_inputs
from experiments import (
    ablation,
    categories,
    claims,
    classification,
    curves,
    findings,
    full_resolution,
    kitti_registration,
    masking_sweep,
    paper,
    registry,
    report,
    reproduce,
    retrain_spread,
)
from tests.helpers import lsa_emd

EVAL_POINTS = 128  # the tiny model outputs 32 x 4 = 128 points


def _value(cell: str):
    """A markdown cell's number: None for "—", a pair for "ours / paper"."""
    if " / " in cell:
        return tuple(_value(c) for c in cell.split(" / "))
    return None if cell == "—" else float(cell)


def _row(md: str, label: str) -> dict:
    """The row labelled `label` of a markdown table in `md`, as {column header: value}."""
    lines = md.splitlines()
    split = lambda line: [c.strip() for c in line.strip().strip("|").split("|")]
    for i, line in enumerate(lines):
        if line.startswith("|") and split(line)[0] == label:
            j = i
            while not set(lines[j].replace("|", "")) <= set("-: "):
                j -= 1
            return dict(zip(split(lines[j - 1])[1:], map(_value, split(line)[1:])))
    raise AssertionError(f"no row {label!r} in the table")


@pytest.fixture(scope="session")
def env(tmp_path_factory):
    from dpcgjax.data.build import build
    from dpcgjax.data.kitti import build_kitti

    tmp = tmp_path_factory.mktemp("experiments")
    root = build(
        tmp / "data",
        per_category=3,
        seed=0,
        workers=1,
        categories=("airplane", "car", "chair"),
        progress=False,
    )
    kitti_root = tmp / "kitti"
    build_kitti(kitti_root, 2, 3, seed=0, progress=False)
    runs = registry.Runs(preset="tiny", root=tmp / "runs", data=str(root))
    registry.ensure_gan(runs)  # trains the tiny N-DPC and its GAN once for every test below

    def argv(out: str, eval_points: bool = True) -> list[str]:
        return [
            "--config",
            "tiny",
            "--runs",
            str(runs.root),
            "--data",
            str(root),
            "--out",
            str(tmp / out),
            "--models",
            "ned,dpcg",
        ] + (["--eval-points", str(EVAL_POINTS)] if eval_points else [])

    return SimpleNamespace(tmp=tmp, root=root, kitti=kitti_root, runs=runs, argv=argv)


def _outputs(path: pathlib.Path, *names: str) -> None:
    for name in ("table.md", "results.json", *names):
        assert (path / name).is_file() and (path / name).stat().st_size > 0, name


def test_categories_table_i(env):
    args = categories.build_args(env.argv("results"))
    results = categories.run(args)
    out = env.tmp / "results" / "categories"
    _outputs(out, "depth_grid.png")
    table = (out / "table.md").read_text()
    header = next(line for line in table.splitlines() if line.startswith("| Category"))
    assert header.split(" | ")[1:4] == ["chair", "car", "airplane"]  # the paper's column order
    assert set(results) == {"ned", "dpcg"}
    for r in results.values():
        assert set(r["per_category"]) == {"airplane", "car", "chair"}
        assert all(v["n"] == 1 and v["emd_x10"] > 0 for v in r["per_category"].values())
        assert r["emd_x10"] == pytest.approx(
            np.mean([v["emd_x10"] for v in r["per_category"].values()])
        )
    assert results["ned"]["emd_x10"] != results["dpcg"]["emd_x10"]  # G changes the completion
    # the same figure, scored directly on depth view 0 of the test split, for N-DPC
    partials, completes, labels = registry.test_items(env.runs.data_root())
    predict, n_input = registry.predictor(env.runs, "ned", train_missing=False)
    ecfg = EvalConfig(n_input=n_input, eval_points=EVAL_POINTS, batch_size=8)
    direct = evaluate(predict, partials, completes, labels, ecfg)
    assert direct["emd_x10"] == pytest.approx(results["ned"]["emd_x10"])
    assert json.loads((out / "results.json").read_text())["categories"] == [
        "chair",
        "car",
        "airplane",
    ]


def test_masking_sweep_tables_ii_iii_with_default_eval_points(env):
    """The default --eval-points (2048) exceeds the tiny model's 128 outputs: EMD then runs on
    subsets of 128, the same figure as asking for 128."""
    args = masking_sweep.build_args(env.argv("sweep", eval_points=False) + ["--ratios", "0.5,0.8"])
    assert args.eval_points > EVAL_POINTS
    results = masking_sweep.run(args)
    out = env.tmp / "sweep" / "masking_sweep"
    _outputs(out, "fig5_grid.png")
    assert set(results) == {"ned", "dpcg"} and set(results["dpcg"]) == {"0.5", "0.8"}
    _, completes, labels = registry.test_items(env.runs.data_root())
    predict, n_input = registry.predictor(env.runs, "dpcg", train_missing=False)
    ecfg = EvalConfig(n_input=n_input, eval_points=EVAL_POINTS, batch_size=8)
    direct = evaluate(predict, masked_inputs(completes, 0.8), completes, labels, ecfg)
    assert results["dpcg"]["0.8"]["emd_x10"] == pytest.approx(direct["emd_x10"])
    assert results["dpcg"]["0.8"]["emd_x10"] != results["dpcg"]["0.5"]["emd_x10"]
    assert "Table III" in (out / "table.md").read_text()


def test_kitti_poses_from_boxes_match_pose_files(env, tmp_path):
    """A real PCN KITTI folder has no poses/: the motion read off the boxes is the same."""
    with_poses = kitti_registration.load_tracklets(env.kitti)
    bare = tmp_path / "kitti"
    shutil.copytree(env.kitti, bare, ignore=shutil.ignore_patterns("poses", "complete"))
    from_boxes = kitti_registration.load_tracklets(bare)
    assert [t["k"] for t in from_boxes] == [t["k"] for t in with_poses]
    for a, b in zip(with_poses, from_boxes):
        assert b["complete"] is None
        np.testing.assert_allclose(np.stack(b["poses"]), np.stack(a["poses"]), atol=1e-6)


def test_kitti_registration_table_iv(env):
    data = kitti_registration.run(
        kitti_registration.build_args(env.argv("results") + ["--kitti", str(env.kitti)])
    )
    out = env.tmp / "results" / "kitti_registration"
    _outputs(out, "fig7a_completion.png", "fig7b_registration.png")
    tracklets = kitti_registration.load_tracklets(env.kitti)
    n_pairs = sum(len(t["cars"]) - 1 for t in tracklets)
    assert set(data["results"]) == {"partial", "ned", "dpcg"}
    for row in data["results"].values():
        assert row["pairs"] == n_pairs
    # Table IV's partial row, recomputed: ICP on the raw scans, eq. 9 as the angle of
    # R_icp R_gt^T (scipy) and eq. 10 as |t_icp - t_gt|, averaged over the pairs
    pairs = kitti_registration._register(
        tracklets, [c.points for t in tracklets for c in t["cars"]], 50
    )
    angles = [np.degrees(Rotation.from_matrix(p["R"] @ p["R_gt"].T).magnitude()) for p in pairs]
    shifts = [np.linalg.norm(p["t"] - p["t_gt"]) for p in pairs]
    assert data["results"]["partial"]["rotation_error_deg"] == pytest.approx(
        np.mean(angles), abs=1e-6
    )
    assert data["results"]["partial"]["translation_error"] == pytest.approx(
        np.mean(shifts), abs=1e-6
    )
    assert np.mean(angles) > 0.1  # ICP on sparse partial scans errs; zero would be a scoring bug
    # the cars really move between frames, so zero error would be a bug, not a result
    assert all(p["gt_translation"] > 0.1 for p in data["pairs"]["partial"])
    assert "Partial input" in (out / "table.md").read_text()
    assert set(data["fidelity"]) == {"ned", "dpcg"}  # the synthetic set has ground truths
    # the completions went back into the sensor frame: near their car's box, not at the origin
    car = tracklets[0]["cars"][0]
    predict, n_input = registry.predictor(env.runs, "dpcg", train_missing=False)
    from dpcgjax.data import kitti

    pts_n, transform = kitti.normalize(car.points, car.corners)
    dense = kitti.denormalize(registry.complete_all(predict, [pts_n], n_input)[0], transform)
    centre = car.corners.mean(0)
    assert np.linalg.norm(dense.mean(0) - centre) < 0.5 * transform.scale < np.linalg.norm(centre)


def test_ensure_kitti_builds_aside_and_renames_into_place(tmp_path, monkeypatch):
    """A half set (no KITTI.json) is replaced, nothing is left beside the finished set, and a
    finished set is never built again."""
    root = tmp_path / "kitti-synthetic"
    (root / "cars").mkdir(parents=True)
    (root / "cars" / "stale.pcd").write_text("cut short")
    assert kitti_registration.ensure_kitti(root, 1, 2, seed=0) == root
    assert (root / "KITTI.json").exists() and not (root / "cars" / "stale.pcd").exists()
    assert [p.name for p in tmp_path.iterdir()] == [root.name]
    tracklets = kitti_registration.load_tracklets(root)
    assert len(tracklets) == 1 and tracklets[0]["complete"].shape == (16384, 3)

    def fail(*args, **kwargs):
        raise AssertionError("rebuilt a finished set")

    monkeypatch.setattr(kitti_registration.kitti, "build_kitti", fail)
    assert kitti_registration.ensure_kitti(root, 1, 2, seed=0) == root


def test_kitti_bad_folder_raises(env, tmp_path):
    with pytest.raises(FileNotFoundError, match="tracklets"):
        kitti_registration.build_args(env.argv("results") + ["--kitti", str(tmp_path)])


def test_classification_table_vii(env):
    args = classification.build_args(
        env.argv("results", eval_points=False) + ["--ratios", "0.5,0.8"]
    )
    data = classification.run(args)
    out = env.tmp / "results" / "classification"
    _outputs(out, "fig8_confusion.png")
    acc = data["accuracy"]
    assert set(acc) == {"ground_truth", "input", "ned", "dpcg"}
    assert set(acc["input"]) == {"0.5", "0.8"}
    assert all(0 <= v <= 1 for row in acc.values() for v in row.values())
    cm = np.array(data["confusion"]["matrix"])
    assert cm.shape == (8, 8) and cm.sum() == 3 and data["confusion"]["model"] == "dpcg"
    assert (env.runs.root / "classifier-tiny" / "summary.json").exists()
    # the input row, recomputed from the saved classifier on the same masked inputs
    from dpcgjax.train.classifier import load_classifier, predict_labels

    params, ccfg = load_classifier(env.runs.root / "classifier-tiny")
    _, completes, labels = registry.test_items(env.runs.data_root())
    pred = predict_labels(
        params, masked_inputs(completes, 0.8), n_points=ccfg.n_points, batch_size=ccfg.batch_size
    )
    assert acc["input"]["0.8"] == pytest.approx(np.mean(pred == labels))
    assert "| Input |" in (out / "table.md").read_text()


def test_ablation_tables_v_vi(env):
    args = ablation.build_args(env.argv("results") + ["--losses", "none,l1", "--chunks", "32,64"])
    data = ablation.run(args)
    out = env.tmp / "results" / "ablation"
    _outputs(out)
    res = data["results"]
    assert set(res) == {"none-d32", "l1-d32", "l1-d64"}
    assert res["l1-d32"]["workdir"] == str(env.runs.gan_dir())  # the default DPCG-Net run, reused
    assert all(v["depth"] > 0 and v["mask80"] > 0 for v in res.values())
    assert res["none-d32"]["depth"] != res["l1-d32"]["depth"]
    table = (out / "table.md").read_text()
    assert "Table V" in table and "Table VI" in table and "With-L1" in table and "d=64" in table


def test_retrain_spread_retrains_the_default_gan_with_another_seed(env):
    args = retrain_spread.build_args(env.argv("results") + ["--gan-seeds", "1"])
    data = retrain_spread.run(args)
    _outputs(env.tmp / "results" / "retrain_spread")
    res = data["results"]
    assert data["seeds"] == [0, 1]
    assert res["0"]["workdir"] == str(env.runs.gan_dir())  # the default run, not retrained
    seeded = pathlib.Path(res["1"]["workdir"])
    assert json.loads((seeded / "config.json").read_text())["seed"] == 1
    assert res["1"]["depth"] != res["0"]["depth"]  # another init and data order
    # scored as the ablation scores its (L1, default d) cell
    abl = ablation.run(  # its own folder: results/ holds the ablation of other settings
        ablation.build_args(env.argv("spread") + ["--losses", "l1", "--chunks", "32"])
    )
    assert res["0"]["depth"] == abl["results"]["l1-d32"]["depth"]
    assert res["0"]["mask80"] == abl["results"]["l1-d32"]["mask80"]
    with pytest.raises(ValueError, match="--gan-seeds"):
        retrain_spread.build_args(["--gan-seeds", "a"])


def test_ablation_checks_inputs(env):
    with pytest.raises(ValueError, match="divide the GFV size 128"):
        ablation.run(ablation.build_args(env.argv("checks") + ["--chunks", "48"]))
    with pytest.raises(ValueError, match="--losses"):
        ablation.run(ablation.build_args(env.argv("checks") + ["--losses", "l3"]))
    assert (
        env.runs.gan_dir("l1", None, epochs=1) != env.runs.gan_dir()
    )  # a shortened retrain never reuses the full run
    longer = dataclasses.replace(env.runs, baseline_steps=7)
    assert longer.ed_dir("fc") != env.runs.ed_dir(
        "fc"
    )  # nor does a baseline trained for other steps
    assert longer.ed_dir() == env.runs.ed_dir()  # N-DPC is not a baseline


def test_paper_tables_satisfy_paper_claims():
    verdicts = claims.claims(paper.PAPER)
    assert set(verdicts) == set(paper.HEADINGS)
    assert {v for v, _ in verdicts.values()} == {claims.HOLDS}, verdicts
    assert "50%: +2.0%" in verdicts["II"][1]  # the paper: DPCG-Net leads N-DPC by 2 % at 50 %


def test_claims_can_fail():
    assert claims.claim_gain_grows({0.3: 1.0, 0.8: 1.0}, {0.3: 0.9, 0.8: 1.0})[0] == claims.FAILS
    assert (
        claims.claim_gain_grows({0.3: 1.0, 0.5: 1.0, 0.8: 1.0}, {0.3: 1.0, 0.5: 0.8, 0.8: 0.9})[0]
        == claims.PARTLY
    )
    assert (
        claims.claim_cuts_error(
            {"rotation": 5, "translation": 1}, {"rotation": 6, "translation": 0.5}
        )[0]
        == claims.PARTLY
    )
    assert claims.claim_beats_input({0.8: 50.0}, {0.8: 40.0})[0] == claims.FAILS
    assert claims.claim_best({"depth": {"none": 0.5, "l1": 0.6}}, "l1")[0] == claims.FAILS
    assert claims.claim_comparable(0.6, 0.7)[0] == claims.FAILS
    assert claims.claim_lowest({"ned": 0.8, "pcn": 0.7, "dpcg": 0.75})[0] == claims.PARTLY
    assert claims.claims({})["IV"][0] == claims.MISSING


def test_reproduce_writes_report(env):
    argv = env.argv("repro") + [
        "--kitti",
        str(env.kitti),
        "--losses",
        "none,l1",
        "--chunks",
        "32,64",
        "--ratios",
        "0.3,0.8",
    ]
    result = reproduce.run(reproduce.build_args(argv))
    out = env.tmp / "repro"
    text = (out / "REPORT.md").read_text()
    for heading in paper.HEADINGS.values():
        assert f"## {heading}" in text
    assert "Not run yet" not in text
    for name in findings.EXPERIMENTS:
        assert (out / name / "results.json").exists()
    # every linked figure exists
    links = [line.split("](")[1].rstrip(")") for line in text.splitlines() if line.startswith("![")]
    assert len(links) == 6 and all((out / link).is_file() for link in links)
    # the claims in the report are the ones computed from the written numbers
    assert set(result["claims"]) == set(paper.HEADINGS)
    for key, (verdict, _) in result["claims"].items():
        assert verdict in (claims.HOLDS, claims.PARTLY, claims.FAILS)
        assert f"Claim: {paper.CLAIM_TEXT[key]}: **{verdict}**" in text
    # ours / paper: the paper's 80 % DPCG-Net EMD sits beside ours
    assert " / 0.845 |" in text
    # each table with an EMD (I-VI) says which EMD it uses
    assert text.count(f"exact (the optimal assignment, scipy LSA) on random {EVAL_POINTS}-") == 6
    # the budget, read from the run: 30 steps of 4 samples, its curve beside the report
    record = json.loads((out / "report.json").read_text())
    ed_cfg = env.runs.ed_config()
    assert record["budget"] == {"ned": ed_cfg.num_steps * ed_cfg.batch_size}
    assert 0 < record["wall_s"]["ned"] < 3600
    assert "## Training budget" in text and "120 samples each" in text
    assert (out / "curves" / curves.FIGURE).is_file()
    rows = [json.loads(x) for x in (env.runs.ed_dir() / "metrics.jsonl").read_text().splitlines()]
    final = [r["emd_x10"] for r in rows if r["split"] == "val"][-1]  # the tiny preset has no EMA
    assert "| N-DPC | 120 | 30 |" in text and f"| {final:.3f} (step 30) |" in text
    # run again with every run present: the same report, byte for byte
    before = {p: (out / p).read_bytes() for p in ("REPORT.md", "report.json")}
    reproduce.run(reproduce.build_args(argv))
    assert {p: (out / p).read_bytes() for p in before} == before


def test_report_states_each_tables_emd():
    assert "not recorded" in report.emd_line(None)
    sparse = report.emd_line({"points": None, "solver": "sparse"}, fidelity=True)
    assert sparse.startswith("The completion fidelity's EMD: the certified lower bound")
    assert sparse.endswith("on the full clouds.")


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
        row, full = _row(text, label), results["depth"][model]["full"]  # Table I's row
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
    row = _row(md, "DPCG-Net (ours) (1 shapes), full")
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
    assert _row(text, "Depth, full clouds") == {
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


@pytest.mark.slow
def test_train_all_resumes_after_sigterm_and_curves_read_the_run(env, capsys):
    import os
    import signal
    import threading
    import time

    from experiments import train_all

    base = ["--config", "tiny", "--runs", str(env.runs.root), "--data", str(env.root)]
    argv = base + ["--baseline-steps", "200", "--jobs", "ed-fc"]
    runs = dataclasses.replace(env.runs, baseline_steps=200)
    metrics = runs.ed_dir("fc") / "metrics.jsonl"

    def stop_once_training():  # SIGTERM as `kill` sends it, once the first rows are logged
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            if metrics.exists() and metrics.read_text().count('"train"') >= 2:
                os.kill(os.getpid(), signal.SIGTERM)
                return
            time.sleep(0.05)

    threading.Thread(target=stop_once_training, daemon=True).start()
    with pytest.raises(SystemExit) as e:
        train_all.run(train_all.build_args(argv))
    assert e.value.code == 128 + signal.SIGTERM
    assert "interrupted in ed-fc" in capsys.readouterr().err
    job = train_all.select(train_all.jobs(runs), "ed-fc")[0]
    assert train_all.status(job).startswith("resumes after step")
    result = train_all.run(train_all.build_args(argv))  # the same command goes on
    assert result["left"] == [] and set(result["trained"]) == {"ed-fc"}
    rows = [json.loads(x) for x in metrics.read_text().splitlines()]
    train_steps = [r["step"] for r in rows if r["split"] == "train"]
    assert train_steps == sorted(set(train_steps)) and train_steps[-1] == 200
    assert train_all.run(train_all.build_args(argv))["trained"] == {}  # finished: skipped
    out = env.tmp / "curves-fc"
    more = ["--baseline-steps", "200", "--models", "fc,ned", "--out", str(out)]
    data = curves.run(curves.build_args(base + more))
    assert data["budget"] == {"fc": 200 * 4, "ned": 30 * 4}
    assert [p["step"] for p in data["runs"]["fc"]["curve"]][-1] == 200
    assert (out / "curves" / curves.FIGURE).is_file()
