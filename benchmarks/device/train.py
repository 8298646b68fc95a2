"""The train stage: the preset's encoder-decoder for the time left, its weights, curves and
test-split scores."""

from __future__ import annotations

import dataclasses
import pathlib
import shutil
import statistics

from benchmarks.device.plan import Stage, presets, read_json


def train(st: Stage, s: dict, work: pathlib.Path, out: pathlib.Path, parts: pathlib.Path) -> None:
    """The preset's encoder-decoder for the time left; its weights, curves and a test figure."""
    from dpcgjax.api import WEIGHTS_DIR, save_weights
    from dpcgjax.train import ed

    built = read_json(parts / "data.json") or {}
    if built.get("status") != "ok":
        st.rec["status"] = "skipped"
        st.rec["skipped"].append(f"no data: the data stage is {built.get('status', 'not run')}")
        return
    ed_cfg, _ = presets(s)
    shipped = WEIGHTS_DIR / f"{s['preset']}.npz"
    cfg = dataclasses.replace(
        ed_cfg,
        data=dataclasses.replace(ed_cfg.data, root=built["root"]),
        n_val=s["n_val"],
        eval_points=s["eval_points"],
        eval_every=10**9,  # the loop evaluates and saves at its last step
        ckpt_every=10**9,
        init_from=s["preset"] if shipped.exists() else None,
    )
    st.rec.update(
        preset=s["preset"],
        start="shipped weights " + shipped.name if shipped.exists() else "scratch",
        n_val=s["n_val"],
        eval_points=s["eval_points"],
    )
    # after the time limit: validation, saving, the weights, the test split and its figure
    reserve = 20 + 0.3 * (s["n_val"] + 2 * s["n_test"]) if s["compare_shipped"] else 6
    limit = st.left() - reserve - 10  # 10 s: loading the data and opening the run
    if limit < 5:
        st.rec["status"] = "skipped"
        st.rec["skipped"].append(f"{limit:.0f} s of training left")
        return
    st.rec["time_limit_s"] = round(limit, 1)
    workdir = work / f"train-{s['preset']}"
    if workdir.exists():
        shutil.rmtree(workdir)  # a run of its own, not the sequel of an earlier call's
    st.save()
    summary = st.attempt("training", lambda: ed.train_and_evaluate(cfg, workdir, limit))
    if summary:
        st.rec.update(step=summary["step"], train_wall_s=summary["wall_s"], val=summary["val"])
    rows = st.attempt("metrics", lambda: train_rates(workdir / "metrics.jsonl"))
    if rows:
        st.rec.update(rows)
    for name in ("metrics.jsonl", "curves.png"):
        if (workdir / name).exists():
            shutil.copy(workdir / name, out / name)
    st.save()
    loaded = st.attempt("loading the run", lambda: ed.load_ed(workdir, which="latest"))
    if loaded is None:
        st.rec["status"] = "failed"
        return
    params, run_cfg = loaded
    weights = out / f"{s['preset']}-ed.npz"
    st.attempt("weights", lambda: save_weights(weights, params, run_cfg))
    if weights.exists():
        st.rec["weights"] = {"file": weights.name, "bytes": weights.stat().st_size}
    st.save()
    test = st.attempt("test split", lambda: test_split(st, s, params, run_cfg, out))
    if test:
        st.rec["test"] = test
    st.rec["status"] = "ok" if summary and weights.exists() else "failed"


def train_rates(path: pathlib.Path) -> dict:
    """The training rows' last loss and the median samples/s of the loop's steady state."""
    from dpcgjax.train.loop import read_metrics as rows_of

    rows = [r for r in rows_of(path, drop_torn=True) if r.get("split") == "train"]
    rates = [r["samples_per_s"] for r in rows[1:]]  # the first row holds the compile
    out = {"logged_rows": len(rows)}
    if rows:
        out["last_train"] = {k: rows[-1][k] for k in ("step", "loss") if k in rows[-1]}
    if rates:
        out["samples_per_s_median"] = statistics.median(rates)
    return out


def test_split(st: Stage, s: dict, params, cfg, out: pathlib.Path) -> dict:
    """The trained ED (N-DPC) on test-split shapes, against the shipped model on the same
    shapes, and a figure of them (partial, completion, ground truth)."""
    import numpy as np

    from dpcgjax.api import load_weights, resolve_checkpoint
    from dpcgjax.completion import complete_batch
    from dpcgjax.data.pcn import load_packed
    from dpcgjax.data.synthetic import CATEGORIES
    from dpcgjax.evaluation import EvalConfig, complete_items, evaluate
    from dpcgjax.train.ed import validation_items
    from dpcgjax.viz import plot_clouds

    partials, completes, labels = validation_items(
        load_packed(pathlib.Path(cfg.data.root), "test"), s["n_test"], cfg.seed
    )
    res = {"shapes": len(partials), "eval_points": s["eval_points"]}

    def scores(p, c):
        predict = lambda pts: np.asarray(complete_batch(p, None, pts, model_cfg=c.model)["dense"])
        ecfg = EvalConfig(n_input=c.data.n_input, eval_points=s["eval_points"], batch_size=8)
        return evaluate(predict, partials, completes, labels, ecfg), predict

    res["trained"], predict = scores(params, cfg)
    st.save()
    name = s["compare_shipped"]
    if name and st.afford(f"test split with {name}", 20):
        shipped, shipped_cfg = load_weights(resolve_checkpoint(name))[:2]
        res[name] = scores(shipped, shipped_cfg)[0]
    per_cat = {}
    for i, lab in enumerate(labels):
        per_cat.setdefault(int(lab), i)
    show = list(per_cat.values())[:8]  # one shape per category
    ecfg = EvalConfig(n_input=cfg.data.n_input, eval_points=s["eval_points"], batch_size=8)
    dense, _ = complete_items(predict, [partials[i] for i in show], ecfg)
    rows = [[partials[i], dense[k], completes[i]] for k, i in enumerate(show)]
    titles = [[f"{CATEGORIES[int(labels[i])]} partial", "completion", "ground truth"] for i in show]
    st.attempt("figure", lambda: plot_clouds(rows, titles, out / "test-split.png"))
    return res
