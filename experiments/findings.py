"""Our numbers, from the experiments' results.json files, in the paper's layout
(`experiments.paper.PAPER`), so the claims and the report read ours and the paper's alike.
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Sequence

from experiments import registry
from experiments.claims import claim_best, claim_comparable, claim_gain_grows, mean_of
from experiments.paper import LOSS_SHORT, PAPER_D

EXPERIMENTS = ("masking_sweep", "categories", "kitti_registration", "ablation", "classification")
# The tables' EMD on the full clouds, the paper's metric (hours on 2 cores, so
# `--full-resolution` opts in; the report shows the conditions scored in full).
FULL = "full_resolution"
SPREAD = "retrain_spread"  # run on its own (a GAN retrain per seed); read where present
CURVES = "curves"  # the encoder-decoders' budget and validation curves (`experiments.curves`)
FULL_TAG = "@full"


def load_results(out: pathlib.Path) -> dict[str, dict | None]:
    """{experiment: its results.json, or None where it has not run}."""
    found = {}
    for name in EXPERIMENTS + (FULL, SPREAD, CURVES):
        path = out / name / "results.json"
        found[name] = json.loads(path.read_text()) if path.exists() else None
    return found


def _by_ratio(d: dict) -> dict[float, float]:
    return {float(k): v for k, v in d.items()}


def ours(found: dict) -> dict:
    """Our tables in PAPER's layout (absent tables are left out)."""
    t: dict = {}
    if (m := found.get("masking_sweep")) is not None:
        res = m["results"]
        t["II"] = {
            model: _by_ratio({r: v["emd_x10"] for r, v in by_r.items()})
            for model, by_r in res.items()
        }
        top = str(max(float(r) for r in next(iter(res.values()))))
        t["III"] = {
            model: {c: x["emd_x10"] for c, x in by_r[top]["per_category"].items()}
            | {"mean": by_r[top]["emd_x10"]}
            for model, by_r in res.items()
            if top in by_r
        }
    if (c := found.get("categories")) is not None:
        t["I"] = {
            model: {k: x["emd_x10"] for k, x in r["per_category"].items()} | {"mean": r["emd_x10"]}
            for model, r in c["results"].items()
        }
    if (k := found.get("kitti_registration")) is not None:
        t["IV"] = {
            model: {"rotation": r["rotation_error_deg"], "translation": r["translation_error"]}
            for model, r in k["results"].items()
        }
    if (a := found.get("ablation")) is not None:
        res, d0 = a["results"], a["default_chunk"]
        t["V"] = {
            row: {v["feature_loss"]: v[row] for v in res.values() if v["chunk"] == d0}
            for row in ("depth", "mask80")
        }
        # chunk sizes scaled to the paper's (half / default / twice -> 64 / 128 / 256)
        t["VI"] = {
            row: {
                v["chunk"] * PAPER_D // d0: v[row]
                for v in res.values()
                if v["feature_loss"] == "l1"
            }
            for row in ("depth", "mask80")
        }
        t["VI_d"] = {
            v["chunk"] * PAPER_D // d0: v["chunk"]
            for v in res.values()
            if v["feature_loss"] == "l1"
        }
        t["epochs"] = a.get("epochs")
    if (c := found.get("classification")) is not None:
        t["VII"] = {
            row: {float(r): 100 * x for r, x in by_r.items()}
            for row, by_r in c["accuracy"].items()
            if row != "ground_truth"
        }
    return t


def ours_full(found: dict) -> dict:
    """The full-resolution EMD in PAPER's layout, from the conditions every test shape of which
    has been scored: rows keyed "<model>@full" in Tables I-III, "<input>@full" in V and VI
    (DPCG-Net's retrained variants); "IV": {model: completion fidelity}."""
    from experiments.full_resolution import KITTI, VARIANT_CONDITIONS, condition_ratio, run_of

    res = found.get(FULL)
    if res is None:
        return {}
    done = {
        cond: {m: s for m, s in by_model.items() if s["complete"]}
        for cond, by_model in res["conditions"].items()
    }
    t: dict = {}
    for cond, by_model in done.items():
        models = {m: s["full"] for m, s in by_model.items() if m in registry.MODELS}
        if cond == "depth":
            t["I"] = {m + FULL_TAG: full for m, full in models.items()}
        if cond == KITTI:
            t["IV"] = {m: full["mean"] for m, full in models.items()}  # fidelity, not a row
        if cond in ("depth", KITTI):
            continue
        ratio = condition_ratio(cond)
        for m, full in models.items():
            t.setdefault("II", {}).setdefault(m + FULL_TAG, {})[ratio] = full["mean"]
            if ratio == 0.8:
                t.setdefault("III", {})[m + FULL_TAG] = full
    d0 = res.get("default_chunk")  # absent from results scored before the variants were
    abl = found.get("ablation")  # a row waits for every column of its table, where known
    columns = (
        {"V": set(abl["losses"]), "VI": {d * PAPER_D // d0 for d in abl["chunks"]}}
        if abl and d0
        else {}
    )
    for cond in VARIANT_CONDITIONS if d0 else ():
        runs = {
            run_of(m, d0): s["full"]["mean"]
            for m, s in done.get(cond, {}).items()
            if m == "dpcg" or m not in registry.MODELS
        }
        table_v = {loss: x for (loss, d), x in runs.items() if d == d0}
        table_vi = {d * PAPER_D // d0: x for (loss, d), x in runs.items() if loss == "l1"}
        for key, row in (("V", table_v), ("VI", table_vi)):
            if len(row) >= 2 and set(row) >= columns.get(key, set()):
                t.setdefault(key, {})[cond + FULL_TAG] = row
    return {k: v for k, v in t.items() if v}


def with_full(
    ours_t: dict, full_t: dict, paper_t: dict, rows: Sequence[str] = registry.MODELS
) -> tuple[dict, dict, list[str]]:
    """(our rows, the paper's rows, the full-resolution row keys) of one table: each
    full-resolution row sits beside the paper's value of the same row (a model or an input),
    which is the paper's 16384-point EMD."""
    keys = [m + FULL_TAG for m in rows if m + FULL_TAG in full_t]
    paper = paper_t | {k: paper_t.get(k.removesuffix(FULL_TAG), {}) for k in keys}
    return ours_t | full_t, paper, keys


def full_claims(full_t: dict, default_chunk: int | None = None) -> dict[str, tuple[str, str]]:
    """Claims I, II (N-DPC and DPCG-Net), V and VI (DPCG-Net's variants) on the
    full-resolution rows."""
    strip = {k: {m.removesuffix(FULL_TAG): v for m, v in t.items()} for k, t in full_t.items()}
    out = {}
    if {"ned", "dpcg"} <= set(strip.get("I", {})):
        out["I"] = claim_comparable(mean_of(strip["I"]["ned"]), mean_of(strip["I"]["dpcg"]))
    if {"ned", "dpcg"} <= set(strip.get("II", {})):
        out["II"] = claim_gain_grows(strip["II"]["ned"], strip["II"]["dpcg"])
    if "V" in strip:
        out["V"] = claim_best(strip["V"], "l1", lambda k: LOSS_SHORT.get(k, k))
    if "VI" in strip and default_chunk:
        out["VI"] = claim_best(strip["VI"], PAPER_D, lambda k: f"d={k * default_chunk // PAPER_D}")
    return out
