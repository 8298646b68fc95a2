"""The paper's experiments end to end on the `tiny` preset: a real tiny synthetic build (3 models
in each of airplane, car, chair: one test model each), a real tiny KITTI-format set, and tiny
ED/GAN runs trained once per session and shared by every experiment."""

import dataclasses
import json
import pathlib
import shutil

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dpcgjax.evaluation import EvalConfig, evaluate, masked_inputs
from experiments import (
    ablation,
    categories,
    claims,
    classification,
    curves,
    findings,
    kitti_registration,
    masking_sweep,
    paper,
    registry,
    report,
    reproduce,
    retrain_spread,
)
from tests.experiments.tables import EVAL_POINTS, outputs_exist


def test_categories_table_i(env):
    args = categories.build_args(env.argv("results"))
    results = categories.run(args)
    out = env.tmp / "results" / "categories"
    outputs_exist(out, "depth_grid.png")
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
    outputs_exist(out, "fig5_grid.png")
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
    outputs_exist(out, "fig7a_completion.png", "fig7b_registration.png")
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
    outputs_exist(out, "fig8_confusion.png")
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
    outputs_exist(out)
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
    outputs_exist(env.tmp / "results" / "retrain_spread")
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
