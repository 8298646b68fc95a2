"""Every table of the paper's section IV in one go, and `results/REPORT.md` beside the paper's.

    python -m experiments.reproduce [--config cpu] [--epochs E] [--kitti DIR]   (= make reproduce)

Runs masking_sweep (Tables II, III, Fig. 5), categories (Table I), kitti_registration
(Table IV, Fig. 7), ablation (Tables V, VI) and classification (Table VII, Fig. 8) on the same
preset and runs (missing runs are trained on demand), then writes the report: each table with
our number and the paper's side by side, and one line per table saying whether the paper's
qualitative claim holds here, computed from the numbers. `--full-resolution` also scores
N-DPC and DPCG-Net on the full 16384-point clouds in Tables I-III, Table IV's completion
fidelity, and DPCG-Net's retrained variants of Tables V-VI (`experiments.full_resolution`;
hours on 2 cores), and the report shows those rows and claims wherever they have been scored.
`--report-only` rewrites the report from the experiments' `results.json` files without running
anything.
"""

from __future__ import annotations

import importlib
import json
import pathlib
from collections.abc import Sequence

import numpy as np
from tqdm.auto import tqdm

from experiments import output, registry
from experiments.ablation import LOSS_COLUMN
from experiments.categories import COLUMN, PAPER_ORDER

EXPERIMENTS = ("masking_sweep", "categories", "kitti_registration", "ablation", "classification")
# The tables' EMD on the full clouds, the paper's metric (hours on 2 cores, so
# `--full-resolution` opts in; the report shows the conditions scored in full).
FULL = "full_resolution"
SPREAD = "retrain_spread"  # run on its own (a GAN retrain per seed); read where present
FULL_TAG = "@full"

# The paper's tables (section IV), transcribed from the seed paper; model keys as in
# registry.LABELS ("ned" = N-DPC, "dpcg" = DPCG-Net), categories as in dpcgjax ("watercraft" =
# the paper's "vessel"), ratios as fractions.
PAPER = {
    # Table I: EMD (x10) on ShapeNet, depth partials, per category (no mean column in the paper).
    "I": {
        "fc": {
            "chair": 1.897,
            "car": 1.573,
            "cabinet": 2.147,
            "airplane": 0.736,
            "sofa": 1.915,
            "lamp": 2.406,
            "table": 1.611,
            "watercraft": 1.418,
        },
        "folding": {
            "chair": 2.749,
            "car": 1.613,
            "cabinet": 1.787,
            "airplane": 1.406,
            "sofa": 2.224,
            "lamp": 3.208,
            "table": 1.757,
            "watercraft": 1.855,
        },
        "topnet": {
            "chair": 1.217,
            "car": 0.643,
            "cabinet": 0.918,
            "airplane": 0.712,
            "sofa": 1.189,
            "lamp": 2.19,
            "table": 0.827,
            "watercraft": 1.037,
        },
        "pcn": {
            "chair": 0.681,
            "car": 0.550,
            "cabinet": 0.707,
            "airplane": 0.388,
            "sofa": 0.724,
            "lamp": 0.846,
            "table": 0.601,
            "watercraft": 0.627,
        },
        "ned": {
            "chair": 0.638,
            "car": 0.531,
            "cabinet": 0.646,
            "airplane": 0.385,
            "sofa": 0.622,
            "lamp": 0.841,
            "table": 0.572,
            "watercraft": 0.605,
        },
        "dpcg": {
            "chair": 0.655,
            "car": 0.547,
            "cabinet": 0.611,
            "airplane": 0.392,
            "sofa": 0.597,
            "lamp": 0.868,
            "table": 0.576,
            "watercraft": 0.646,
        },
    },
    # Table II: EMD (x10) on the masking test, by missing ratio.
    "II": {
        "fc": {0.3: 1.701, 0.5: 1.739, 0.6: 1.809, 0.8: 1.984},
        "folding": {0.3: 2.016, 0.5: 2.176, 0.6: 2.325, 0.8: 2.531},
        "topnet": {0.3: 1.018, 0.5: 1.178, 0.6: 1.325, 0.8: 1.606},
        "pcn": {0.3: 0.627, 0.5: 0.731, 0.6: 0.825, 0.8: 1.049},
        "ned": {0.3: 0.590, 0.5: 0.665, 0.6: 0.747, 0.8: 0.936},
        "dpcg": {0.3: 0.611, 0.5: 0.652, 0.6: 0.695, 0.8: 0.845},
    },
    # Table III: EMD (x10) per category at 80 % missing, with the mean.
    "III": {
        "fc": {
            "chair": 2.309,
            "car": 1.635,
            "cabinet": 2.476,
            "airplane": 0.994,
            "sofa": 2.048,
            "lamp": 2.759,
            "table": 1.918,
            "watercraft": 1.733,
            "mean": 1.984,
        },
        "folding": {
            "chair": 3.164,
            "car": 2.104,
            "cabinet": 2.519,
            "airplane": 1.945,
            "sofa": 2.645,
            "lamp": 3.352,
            "table": 2.335,
            "watercraft": 2.182,
            "mean": 2.531,
        },
        "topnet": {
            "chair": 1.973,
            "car": 1.098,
            "cabinet": 1.682,
            "airplane": 1.317,
            "sofa": 1.228,
            "lamp": 2.753,
            "table": 1.22,
            "watercraft": 1.577,
            "mean": 1.606,
        },
        "pcn": {
            "chair": 1.246,
            "car": 0.701,
            "cabinet": 1.178,
            "airplane": 0.706,
            "sofa": 0.836,
            "lamp": 1.69,
            "table": 1.011,
            "watercraft": 1.028,
            "mean": 1.049,
        },
        "ned": {
            "chair": 1.112,
            "car": 0.718,
            "cabinet": 0.838,
            "airplane": 0.675,
            "sofa": 0.739,
            "lamp": 1.595,
            "table": 0.846,
            "watercraft": 0.962,
            "mean": 0.936,
        },
        "dpcg": {
            "chair": 0.982,
            "car": 0.636,
            "cabinet": 0.668,
            "airplane": 0.595,
            "sofa": 0.665,
            "lamp": 1.553,
            "table": 0.787,
            "watercraft": 0.871,
            "mean": 0.845,
        },
    },
    # Table IV: mean registration error on KITTI cars (rotation error in degrees, translation
    # error).
    "IV": {
        "partial": {"rotation": 14.09, "translation": 7.11},
        "dpcg": {"rotation": 7.36, "translation": 4.88},
    },
    # Table V: EMD (x10) with no feature loss, L1 (the default) and L2 in G's loss.
    "V": {
        "depth": {"none": 0.685, "l1": 0.611, "l2": 0.632},
        "mask80": {"none": 1.070, "l1": 0.845, "l2": 0.881},
    },
    # Table VI: EMD (x10) for the discriminator's chunk size d (depth: the four-digit values in
    # brackets).
    "VI": {
        "depth": {64: 0.6121, 128: 0.6113, 256: 0.6119},
        "mask80": {64: 0.850, 128: 0.845, 256: 0.861},
    },
    # Table VII: classification accuracy (%) of the masked input and of each model's completion.
    "VII": {
        "input": {0.3: 87.17, 0.5: 70.75, 0.6: 61.50, 0.8: 44.67},
        "fc": {0.3: 94.50, 0.5: 92.17, 0.6: 90.33, 0.8: 81.17},
        "folding": {0.3: 93.50, 0.5: 91.67, 0.6: 91.00, 0.8: 83.67},
        "topnet": {0.3: 95.00, 0.5: 92.58, 0.6: 91.58, 0.8: 84.25},
        "pcn": {0.3: 94.67, 0.5: 92.00, 0.6: 90.67, 0.8: 83.75},
        "ned": {0.3: 94.75, 0.5: 92.25, 0.6: 91.33, 0.8: 84.33},
        "dpcg": {0.3: 94.33, 0.5: 92.17, 0.6: 92.00, 0.8: 86.50},
    },
}
LOSS_SHORT = {"none": "No", "l1": "L1", "l2": "L2"}
PAPER_D = 128  # the paper's default d; Table VI's 64/128/256 are half, it and twice
HEADINGS = {
    "I": "Table I: EMD x10 per category on depth partials",
    "II": "Table II: EMD x10 on the masking test",
    "III": "Table III: EMD x10 per category at 80% missing",
    "IV": "Table IV: registration error on KITTI cars",
    "V": "Table V: feature loss of the generator",
    "VI": "Table VI: chunk size d of the discriminator",
    "VII": "Table VII: classification accuracy (%)",
}
# The experiment whose results.json records how a table's EMD was computed (Table IV: the
# completion fidelity beside the registration errors; Table VII has no EMD).
EMD_SOURCE = {
    "I": "categories",
    "II": "masking_sweep",
    "III": "masking_sweep",
    "IV": "kitti_registration",
    "V": "ablation",
    "VI": "ablation",
}
HOLDS, PARTLY, FAILS, MISSING = "holds", "partly holds", "does not hold", "not measured"


# ---------------------------------------------------------------------------------------------
# Claims: pure functions of plain numbers, so the paper's own tables can be checked with them.


def _pct(x: float) -> str:
    return f"{100 * x:+.1f}%"


def claim_gain_grows(ned: dict[float, float], dpcg: dict[float, float]) -> tuple[str, str]:
    """(a) The GAN's relative gain (N-DPC EMD - DPCG-Net EMD) / N-DPC EMD grows with the ratio."""
    ratios = sorted(set(ned) & set(dpcg))
    if len(ratios) < 2:
        return MISSING, "needs N-DPC and DPCG-Net at two or more ratios"
    gain = [(ned[r] - dpcg[r]) / ned[r] for r in ratios]
    detail = "gain " + ", ".join(f"{int(round(r * 100))}%: {_pct(g)}" for r, g in zip(ratios, gain))
    ahead = sum(g > 0 for g in gain)
    detail += f"; DPCG-Net ahead of N-DPC at {ahead} of {len(gain)} ratios"
    if all(b >= a for a, b in zip(gain, gain[1:])):
        return HOLDS, detail + ", gain non-decreasing"
    return (PARTLY if gain[-1] > gain[0] else FAILS), detail + ", gain not monotone"


def claim_comparable(
    ned_mean: float | None, dpcg_mean: float | None, tol: float = 0.05
) -> tuple[str, str]:
    """Table I: on depth partials DPCG-Net is about as good as N-DPC (no more than `tol` worse)."""
    if ned_mean is None or dpcg_mean is None:
        return MISSING, "needs N-DPC and DPCG-Net"
    rel = (dpcg_mean - ned_mean) / ned_mean
    detail = (
        f"mean EMD x10 DPCG-Net {dpcg_mean:.3f} vs N-DPC {ned_mean:.3f} ({_pct(rel)}; "
        f"within +{100 * tol:.0f}% counts as comparable)"
    )
    return (HOLDS if rel <= tol else FAILS), detail


def claim_lowest(means: dict[str, float], target: str = "dpcg") -> tuple[str, str]:
    """Table III: DPCG-Net has the lowest mean EMD at 80 % missing (partly: below N-DPC only)."""
    if target not in means or len(means) < 2:
        return MISSING, "needs DPCG-Net and another model"
    best = min(means, key=means.get)
    detail = ", ".join(
        f"{registry.LABELS.get(m, m)} {v:.3f}"
        for m, v in sorted(means.items(), key=lambda kv: kv[1])
    )
    if best == target:
        return HOLDS, detail
    return (PARTLY if "ned" in means and means[target] < means["ned"] else FAILS), detail


def claim_beats_input(
    input_acc: dict[float, float], model_acc: dict[float, float]
) -> tuple[str, str]:
    """(b) Completion lifts classification accuracy over the raw partial input, at every ratio."""
    ratios = sorted(set(input_acc) & set(model_acc))
    if not ratios:
        return MISSING, "needs the input and DPCG-Net accuracies"
    wins = [model_acc[r] > input_acc[r] for r in ratios]
    detail = ", ".join(
        f"{int(round(r * 100))}%: {input_acc[r]:.1f} -> {model_acc[r]:.1f}" for r in ratios
    )
    return (HOLDS if all(wins) else PARTLY if any(wins) else FAILS), detail


def claim_cuts_error(partial: dict[str, float], completed: dict[str, float]) -> tuple[str, str]:
    """(c) Completion cuts the ICP rotation and translation errors."""
    if not partial or not completed:
        return MISSING, "needs the partial and DPCG-Net registrations"
    cut = [completed[k] < partial[k] for k in ("rotation", "translation")]
    detail = (
        f"rotation {partial['rotation']:.2f} -> {completed['rotation']:.2f} deg, "
        f"translation {partial['translation']:.3f} -> {completed['translation']:.3f}"
    )
    return (HOLDS if all(cut) else PARTLY if any(cut) else FAILS), detail


def claim_best(rows: dict[str, dict], target, name=str) -> tuple[str, str]:
    """(d), (e): `target` has the lowest EMD in every row (`rows`: row -> {variant: EMD})."""
    rows = {k: v for k, v in rows.items() if target in v and len(v) >= 2}
    if not rows:
        return MISSING, f"needs {name(target)} and another variant"
    wins = [min(v, key=v.get) == target for v in rows.values()]
    detail = "; ".join(
        f"{row}: " + ", ".join(f"{name(k)} {x:.4f}" for k, x in v.items())
        for row, v in rows.items()
    )
    return (HOLDS if all(wins) else PARTLY if any(wins) else FAILS), detail


# ---------------------------------------------------------------------------------------------
# Our numbers, from the experiments' results.json, in the claims' shapes.


def load_results(out: pathlib.Path) -> dict[str, dict | None]:
    """{experiment: its results.json, or None where it has not run}."""
    found = {}
    for name in EXPERIMENTS + (FULL, SPREAD):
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
        out["I"] = claim_comparable(_mean(strip["I"]["ned"]), _mean(strip["I"]["dpcg"]))
    if {"ned", "dpcg"} <= set(strip.get("II", {})):
        out["II"] = claim_gain_grows(strip["II"]["ned"], strip["II"]["dpcg"])
    if "V" in strip:
        out["V"] = claim_best(strip["V"], "l1", lambda k: LOSS_SHORT.get(k, k))
    if "VI" in strip and default_chunk:
        out["VI"] = claim_best(strip["VI"], PAPER_D, lambda k: f"d={k * default_chunk // PAPER_D}")
    return out


def _mean(d: dict | None) -> float | None:
    if not d:
        return None
    return d["mean"] if "mean" in d else float(np.mean(list(d.values())))


def claims(t: dict) -> dict[str, tuple[str, str]]:
    """One (verdict, detail) per table, from tables in PAPER's layout (ours or PAPER itself)."""
    ii, vii, iv = t.get("II", {}), t.get("VII", {}), t.get("IV", {})
    return {
        "I": claim_comparable(_mean(t.get("I", {}).get("ned")), _mean(t.get("I", {}).get("dpcg"))),
        "II": claim_gain_grows(ii.get("ned", {}), ii.get("dpcg", {})),
        "III": claim_lowest({m: _mean(v) for m, v in t.get("III", {}).items()}),
        "IV": claim_cuts_error(iv.get("partial", {}), iv.get("dpcg", {})),
        "V": claim_best(t.get("V", {}), "l1", lambda k: LOSS_SHORT.get(k, k)),
        "VI": claim_best(t.get("VI", {}), PAPER_D, lambda k: f"d={t.get('VI_d', {}).get(k, k)}"),
        "VII": claim_beats_input(vii.get("input", {}), vii.get("dpcg", {})),
    }


CLAIM_TEXT = {
    "I": "On depth partials DPCG-Net is comparable to N-DPC",
    "II": "(a) The GAN's gain over N-DPC grows with the missing ratio",
    "III": "At 80% missing DPCG-Net has the lowest mean EMD",
    "IV": "(c) Completion cuts the ICP rotation and translation errors",
    "V": "(d) The L1 feature loss beats none and L2",
    "VI": "(e) The paper's d (128; here the preset's default) is best",
    "VII": (
        "(b) DPCG-Net's completion lifts classification accuracy over the raw input at every ratio"
    ),
}


# ---------------------------------------------------------------------------------------------
# The report.


def _cell(ours_v, paper_v, fmt: str = ".3f") -> str:
    a = "—" if ours_v is None else format(ours_v, fmt)
    b = "—" if paper_v is None else format(paper_v, fmt)
    return f"{a} / {b}"


def _grid(
    ours_t: dict, paper_t: dict, rows: Sequence, cols: Sequence, row_label, col_label, fmt=".3f"
) -> str:
    body = [
        [row_label(r)]
        + [_cell(ours_t.get(r, {}).get(c), paper_t.get(r, {}).get(c), fmt) for c in cols]
        for r in rows
    ]
    return output.markdown_table([""] + [col_label(c) for c in cols], body)


def _model_rows(*tables: dict) -> list[str]:
    present = set().union(*(set(t) for t in tables))
    return [m for m in registry.MODELS if m in present]


def report(found: dict, preset: str) -> tuple[str, dict]:
    """(REPORT.md text, {table: (verdict, detail)}; "I@full", "II@full", "V@full",
    "VI@full": the claims on the 16384-point rows, where scored)."""
    t, full = ours(found), ours_full(found)
    d0 = (found.get(FULL) or {}).get("default_chunk")
    verdicts = claims(t)
    paper_verdicts = claims(PAPER)
    cat = lambda c: COLUMN.get(c, c)
    pct = lambda r: f"{int(round(r * 100))}%"
    label = lambda m: (
        f"{registry.LABELS[m.removesuffix(FULL_TAG)]}, full clouds"
        if m.endswith(FULL_TAG)
        else registry.LABELS.get(m, m)
    )
    sections: dict[str, list[str]] = {}
    if "I" in t:
        cats = [c for c in PAPER_ORDER if c in next(iter(t["I"].values()))]
        ours_rows = [m for m in _model_rows(t["I"]) if m in t["I"]]
        rows_i, paper_i, full_rows = with_full(t["I"], full.get("I", {}), PAPER["I"])
        sections["I"] = [
            _grid(rows_i, paper_i, ours_rows + full_rows, cats + ["mean"], label, cat),
            "",
            "![depth partials and completions](categories/depth_grid.png)",
        ]
    if "II" in t:
        ratios = sorted(next(iter(t["II"].values())))
        rows = [m for m in _model_rows(t["II"]) if m in t["II"]]
        rows_ii, paper_ii, full_rows = with_full(t["II"], full.get("II", {}), PAPER["II"])
        sections["II"] = [
            _grid(rows_ii, paper_ii, rows + full_rows, ratios, label, pct),
            "",
            "![Fig. 5: completions at 80% missing](masking_sweep/fig5_grid.png)",
        ]
        if "III" in t:
            cats = [c for c in PAPER_ORDER if c in next(iter(t["III"].values()))]
            rows_iii, paper_iii, full_rows = with_full(t["III"], full.get("III", {}), PAPER["III"])
            sections["III"] = [
                _grid(
                    rows_iii,
                    paper_iii,
                    [m for m in rows if m in t["III"]] + full_rows,
                    cats + ["mean"],
                    label,
                    cat,
                )
            ]
    if "IV" in t:
        names = {"partial": "Partial input", "dpcg": "DPCG-Net completion (paper: complete input)"}
        sections["IV"] = [
            _grid(
                t["IV"],
                PAPER["IV"],
                list(t["IV"]),
                ["rotation", "translation"],
                lambda k: names.get(k, f"{label(k)} completion"),
                {"rotation": "Rotation error (deg)", "translation": "Translation error"}.get,
                ".2f",
            ),
            "",
            "Our translation error is in metres (the synthetic scans are metric).",
            "",
            "![Fig. 7a: a car before and after "
            "completion](kitti_registration/fig7a_completion.png)",
            "",
            "![Fig. 7b: a registered pair](kitti_registration/fig7b_registration.png)",
        ]
    if "V" in t:
        losses = [x for x in ("none", "l1", "l2") if x in t["V"]["depth"]]
        rows_v = {"depth": "Depth", "mask80": "80% Missing"}
        row_label = lambda r: (
            f"{rows_v[r.removesuffix(FULL_TAG)]}, full clouds"
            if r.endswith(FULL_TAG)
            else rows_v[r]
        )
        rows_5, paper_5, full_5 = with_full(t["V"], full.get("V", {}), PAPER["V"], list(rows_v))
        sections["V"] = [
            _grid(
                rows_5,
                paper_5,
                list(rows_v) + full_5,
                losses,
                row_label,
                LOSS_COLUMN.get,
                ".4f",
            )
        ]
        ds = sorted(t["VI"]["depth"])
        rows_6, paper_6, full_6 = with_full(t["VI"], full.get("VI", {}), PAPER["VI"], list(rows_v))
        sections["VI"] = [
            _grid(
                rows_6,
                paper_6,
                list(rows_v) + full_6,
                ds,
                row_label,
                lambda d: f"d={t['VI_d'][d]} (paper {d})",
                ".4f",
            )
        ]
        if t.get("epochs"):
            sections["V"] += ["", f"GAN retrains of {t['epochs']} epochs each."]
    if "VII" in t:
        ratios = sorted(t["VII"]["input"])
        rows = ["input"] + [m for m in _model_rows(t["VII"]) if m in t["VII"]]
        sections["VII"] = [
            _grid(
                t["VII"],
                PAPER["VII"],
                rows,
                ratios,
                lambda m: "Input" if m == "input" else label(m),
                pct,
                ".2f",
            ),
            "",
            "![Fig. 8: confusion matrix of DPCG-Net at 80% "
            "missing](classification/fig8_confusion.png)",
        ]
    lines = [
        f"# Reproduction report (preset `{preset}`)",
        "",
        "Every cell is **ours / paper**. Our numbers come from this repository's runs of the "
        "preset above on its own data (by default the embedded synthetic benchmark and synthetic "
        "KITTI-format scans, not ShapeNet/KITTI), so absolute values are not comparable with the "
        "paper's; the claims below compare models within our runs. EMD is x10 as in the paper. "
        "The verdicts are computed from the numbers by `experiments/reproduce.py`; "
        "each is also checked against the paper's own tables (last column).",
        "",
        "## Claims",
        "",
        "| Table | Claim | Here | Detail | Paper's own numbers |",
        "|---|---|---|---|---|",
    ]
    lines += [
        f"| {k} | {CLAIM_TEXT[k]} | **{v[0]}** | {v[1]} | {paper_verdicts[k][0]} |"
        for k, v in verdicts.items()
    ]
    lines += [
        f"| {k} | {CLAIM_TEXT[k]}, on the full clouds | **{v[0]}** | {v[1]} | "
        f"{paper_verdicts[k][0]} |"
        for k, v in full_claims(full, d0).items()
    ]
    lines.append("")
    for key, heading in HEADINGS.items():
        lines += [f"## {heading}", ""]
        lines += sections.get(key, ["Not run yet: `python -m experiments.reproduce` runs it."])
        source = found.get(EMD_SOURCE.get(key, ""))
        if key in sections and source and (key != "IV" or source.get("fidelity")):
            lines += ["", emd_line(source.get("emd"), fidelity=key == "IV")]
        if key == "IV" and key in sections and key in full:
            lines += ["", fidelity_line(full["IV"], source.get("fidelity") if source else None)]
        elif key in sections and key in full:
            lines += ["", full_line(found[FULL])]
            if key in ("V", "VI") and (note := retrain_line(found, key)):
                lines += ["", note]
        if key in ("V", "VI") and key in sections and (note := spread_line(found)):
            lines += ["", note]
        lines += ["", f"Claim: {CLAIM_TEXT[key]}: **{verdicts[key][0]}** ({verdicts[key][1]}).", ""]
    lines += [
        "Per-experiment details (notes, CD, per-pair errors): `"
        + "`, `".join(f"{n}/table.md" for n in EXPERIMENTS + ((FULL,) if full else ()))
        + "`."
    ]
    at_full = {k + FULL_TAG: v for k, v in full_claims(full, d0).items()}
    return "\n".join(lines) + "\n", verdicts | at_full


def emd_line(protocol: dict | None, fidelity: bool = False) -> str:
    """The sentence under a table that says which EMD it uses (`evaluation.emd_protocol`)."""
    what = "The completion fidelity's EMD" if fidelity else "EMD"
    if not protocol:
        return f"{what}: how it was computed is not recorded with these results."
    solver = (
        "exact (the optimal assignment, scipy LSA)"
        if protocol["solver"] == "exact"
        else "the certified lower bound of the multiscale Sinkhorn"
    )
    on = (
        f"random {protocol['points']}-point subsets of output and ground truth, not the "
        "paper's full 16384 points"
        if protocol["points"]
        else "the full clouds"
    )
    return f"{what}: {solver} on {on}."


def full_line(res: dict) -> str:
    """The sentence under Tables I-III that says how their full-cloud rows were scored."""
    rows = [s for by_model in res["conditions"].values() for s in by_model.values()]
    worst = max(s["bracket_max"] for s in rows)
    points = sorted({n for s in rows for n in s["points"]})
    return (
        f"Rows on the full clouds: the certified EMD of all {'/'.join(map(str, points))} "
        'points of output and ground truth (`method="certified"`; the cost of a real '
        f"matching, at most {100 * worst:.2f} % above a feasible dual's bound), on the same "
        "completions, so the paper's own value is beside each (`experiments/full_resolution.py`; "
        "the subsets' calibration against it: `full_resolution/table.md`)."
    )


def retrain_line(found: dict, table: str) -> str | None:
    """Where Table V's or VI's full-cloud rows score other retrains than its subset rows (the
    variants retrained later, on another machine and code), the sentence that says so, with
    both subset means; None where they agree."""
    from experiments.full_resolution import VARIANT_CONDITIONS, model_of

    res, abl = found.get(FULL), found.get("ablation")
    if not res or not abl or not res.get("default_chunk"):
        return None
    d0 = res["default_chunk"]
    differ = []
    for v in abl["results"].values():
        loss, d = v["feature_loss"], v["chunk"]
        if (table == "V" and d != d0) or (table == "VI" and loss != "l1"):
            continue
        model = model_of(loss, d, d0)
        for cond in VARIANT_CONDITIONS:
            s = res["conditions"].get(cond, {}).get(model)
            if s and s["complete"] and abs(s["subset"]["mean"] - v[cond]) > 1e-4 * v[cond]:
                name = LOSS_SHORT[loss] if table == "V" else f"d={d}"
                differ.append(f"{name}, {cond}: {s['subset']['mean']:.4f} against {v[cond]:.4f}")
    if not differ:
        return None
    return (
        "The full-cloud rows score other retrains than the rows above (retrained later, on "
        "another machine and code, which did not reproduce those runs bit for bit): their own "
        f"{res['eval_points']}-point subsets read " + "; ".join(differ) + "."
    )


def spread_line(found: dict) -> str | None:
    """Under Tables V and VI: how far a reseeded retrain of the default run moves its scores
    (`experiments.retrain_spread`), the yardstick for the columns' differences; None where it
    has not run or scored other completions than the ablation's default cell."""
    from experiments.ablation import CONDITIONS, variant_key
    from experiments.retrain_spread import spread

    sp, abl = found.get(SPREAD), found.get("ablation")
    if not sp or not abl or len(sp["seeds"]) < 2:
        return None
    default = abl["results"].get(variant_key("l1", abl["default_chunk"]))
    base = sp["results"][str(sp["seeds"][0])]
    if default is None or any(abs(base[c] - default[c]) > 1e-6 * default[c] for c in CONDITIONS):
        return None
    moved = [spread([sp["results"][str(s)][c] for s in sp["seeds"]]) for c in CONDITIONS]
    others = ", ".join(str(s) for s in sp["seeds"][1:])
    return (
        f"Retrained with seed {others}, the default run (With-L1, d={abl['default_chunk']}) moves "
        f"by {100 * moved[0]:.2f} % on depth and {100 * moved[1]:.2f} % at 80 % missing "
        "(`retrain_spread/table.md`): columns closer than that are within retraining noise."
    )


def fidelity_line(full: dict[str, float], subset: dict | None) -> str:
    """The sentence under Table IV with its completion fidelity on the full clouds."""
    on_subsets = lambda m: (
        f" (subsets {subset[m]['emd_x10']:.3f})" if subset and m in subset else ""
    )
    return (
        "The completion fidelity on the full clouds (certified EMD x10 of all points, "
        "`full_resolution/table.md`): "
        + ", ".join(f"{registry.LABELS[m]} {v:.3f}{on_subsets(m)}" for m, v in full.items())
        + "."
    )


def write_report(out: pathlib.Path, preset: str) -> pathlib.Path:
    text, verdicts = report(load_results(out), preset)
    out.mkdir(parents=True, exist_ok=True)
    (out / "REPORT.md").write_text(text)
    (out / "report.json").write_text(json.dumps({"preset": preset, "claims": verdicts}, indent=2))
    return out / "REPORT.md"


# ---------------------------------------------------------------------------------------------


def experiment_argv(args, name: str) -> list[str]:
    """The command line that `name.build_args` gets from reproduce's arguments."""
    argv = [
        "--config",
        args.config,
        "--runs",
        args.runs,
        "--out",
        args.out,
        "--models",
        args.models,
    ]
    if args.data:
        argv += ["--data", args.data]
    if args.per_category:
        argv += ["--per-category", str(args.per_category)]
    if args.no_train:
        argv.append("--no-train")
    if args.baseline_steps:
        argv += ["--baseline-steps", str(args.baseline_steps)]
    argv += ["--seed", str(args.seed)]
    if name != "classification":
        argv += ["--eval-points", str(args.eval_points)]
    if name == "kitti_registration":
        models = [
            m for m in registry.parse_models(args.models) if m in ("ned", "dpcg")
        ] or registry.parse_models(args.models)
        argv[argv.index("--models") + 1] = ",".join(models)
        if args.kitti:
            argv += ["--kitti", args.kitti]
    if name in ("masking_sweep", "classification") and args.ratios:
        argv += ["--ratios", args.ratios]
    if name == "ablation":
        argv += ["--epochs", str(args.epochs)] if args.epochs else []
        argv += ["--losses", args.losses] if args.losses else []
        argv += ["--chunks", args.chunks] if args.chunks else []
    return argv


def full_argv(args) -> list[str]:
    """`experiments.full_resolution`'s command line from reproduce's arguments: N-DPC and
    DPCG-Net (of those asked for) on Table I's inputs and each of Table II's ratios."""
    models = [m for m in registry.parse_models(args.models) if m in ("ned", "dpcg")]
    ratios = registry.parse_ratios(args.ratios) if args.ratios else list(registry.RATIOS)
    conditions = ["depth"] + [f"mask{int(round(100 * r))}" for r in ratios]
    argv = experiment_argv(args, "categories")
    argv[argv.index("--models") + 1] = ",".join(models)
    argv += ["--kitti", args.kitti] if args.kitti else []
    return argv + [
        "--conditions",
        ",".join(conditions + ["kitti"]),
        "--variants",
        full_variants(args),
    ]


def full_variants(args) -> str:
    """The ablation's variants (as `--losses` / `--chunks` ask) for `full_resolution`; none
    where `--epochs` shortens the retrains (the full rows are of the preset's runs)."""
    from experiments.full_resolution import preset_variants

    if args.epochs:
        return ""
    losses = args.losses.split(",") if args.losses else None
    chunks = [int(d) for d in args.chunks.split(",")] if args.chunks else None
    return ",".join(preset_variants(args.config, losses, chunks))


def run(args) -> dict:
    out = pathlib.Path(args.out)
    if not args.report_only:
        for name in tqdm(EXPERIMENTS, desc="experiments"):
            module = importlib.import_module(f"experiments.{name}")
            module.run(module.build_args(experiment_argv(args, name)))
        if args.full_resolution:
            from experiments import full_resolution

            full_resolution.run(full_resolution.build_args(full_argv(args)))
    path = write_report(out, args.config)
    print(path.read_text())
    return {"report": str(path), "claims": claims(ours(load_results(out)))}


def build_args(argv=None):
    p = registry.base_parser(__doc__.splitlines()[0])
    p.add_argument(
        "--epochs",
        type=int,
        default=None,
        help="GAN epochs of the ablation's retrains (default: the preset's)",
    )
    p.add_argument(
        "--losses", default=None, help="ablation: feature losses of Table V (default none,l1,l2)"
    )
    p.add_argument(
        "--chunks",
        default=None,
        help="ablation: d values of Table VI (default: half, the preset's, twice)",
    )
    p.add_argument(
        "--ratios",
        default=None,
        help="missing ratios of Tables II and VII (default 0.3,0.5,0.6,0.8)",
    )
    p.add_argument(
        "--kitti",
        default=None,
        help="a real KITTI folder in PCN's layout (default: the synthetic set)",
    )
    registry.add_scoring_args(p)
    p.add_argument(
        "--report-only",
        action="store_true",
        help="only rewrite REPORT.md from the existing results",
    )
    p.add_argument(
        "--full-resolution",
        action="store_true",
        help="also score the tables' EMD at 16384 points: N-DPC and DPCG-Net in Tables I-IV, "
        "DPCG-Net's variants in V-VI (hours on 2 cores)",
    )
    args = p.parse_args(argv)
    registry.parse_models(args.models)  # fail before hours of work, not after
    return args


def main(argv=None) -> None:
    registry.cli(run, build_args, argv)


if __name__ == "__main__":
    main()
