"""REPORT.md: each of the paper's tables with our number beside the paper's, one small
renderer per table, and the claims computed from the numbers (`experiments.claims`).
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Sequence

from experiments import output, registry
from experiments.ablation import LOSS_COLUMN
from experiments.categories import COLUMN, PAPER_ORDER
from experiments.claims import claims
from experiments.findings import (
    CURVES,
    EXPERIMENTS,
    FULL,
    FULL_TAG,
    SPREAD,
    full_claims,
    load_results,
    ours,
    ours_full,
    with_full,
)
from experiments.paper import CLAIM_TEXT, HEADINGS, LOSS_SHORT, PAPER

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


def _model_rows(table: dict) -> list[str]:
    """The models of `table`, in the paper's order."""
    return [m for m in registry.MODELS if m in table]


def _model_label(m: str) -> str:
    if m.endswith(FULL_TAG):
        return f"{registry.LABELS[m.removesuffix(FULL_TAG)]}, full clouds"
    return registry.LABELS.get(m, m)


def _category(c: str) -> str:
    return COLUMN.get(c, c)


def _ratio(r: float) -> str:
    return f"{int(round(r * 100))}%"


ABLATION_ROWS = {"depth": "Depth", "mask80": "80% Missing"}  # Tables V and VI's inputs


def _input_label(r: str) -> str:
    if r.endswith(FULL_TAG):
        return f"{ABLATION_ROWS[r.removesuffix(FULL_TAG)]}, full clouds"
    return ABLATION_ROWS[r]


def _per_category(key: str, t: dict, full: dict) -> str:
    """Tables I and III: a model per row, a category per column and the mean."""
    cats = [c for c in PAPER_ORDER if c in next(iter(t[key].values()))]
    rows, paper, full_rows = with_full(t[key], full.get(key, {}), PAPER[key])
    return _grid(
        rows, paper, _model_rows(t[key]) + full_rows, cats + ["mean"], _model_label, _category
    )


def table_i(t: dict, full: dict) -> list[str]:
    return [
        _per_category("I", t, full),
        "",
        "![depth partials and completions](categories/depth_grid.png)",
    ]


def table_ii(t: dict, full: dict) -> list[str]:
    ratios = sorted(next(iter(t["II"].values())))
    rows, paper, full_rows = with_full(t["II"], full.get("II", {}), PAPER["II"])
    return [
        _grid(rows, paper, _model_rows(t["II"]) + full_rows, ratios, _model_label, _ratio),
        "",
        "![Fig. 5: completions at 80% missing](masking_sweep/fig5_grid.png)",
    ]


def table_iii(t: dict, full: dict) -> list[str]:
    return [_per_category("III", t, full)]


def table_iv(t: dict, full: dict) -> list[str]:
    names = {"partial": "Partial input", "dpcg": "DPCG-Net completion (paper: complete input)"}
    cols = {"rotation": "Rotation error (deg)", "translation": "Translation error"}
    return [
        _grid(
            t["IV"],
            PAPER["IV"],
            list(t["IV"]),
            list(cols),
            lambda k: names.get(k, f"{_model_label(k)} completion"),
            cols.get,
            ".2f",
        ),
        "",
        "Our translation error is in metres (the synthetic scans are metric).",
        "",
        "![Fig. 7a: a car before and after completion](kitti_registration/fig7a_completion.png)",
        "",
        "![Fig. 7b: a registered pair](kitti_registration/fig7b_registration.png)",
    ]


def _ablation(key: str, t: dict, full: dict, cols: Sequence, col_label) -> str:
    """Tables V and VI: an input per row (then its full-cloud rows), a variant per column."""
    rows, paper, full_rows = with_full(t[key], full.get(key, {}), PAPER[key], list(ABLATION_ROWS))
    return _grid(rows, paper, list(ABLATION_ROWS) + full_rows, cols, _input_label, col_label, ".4f")


def table_v(t: dict, full: dict) -> list[str]:
    losses = [x for x in ("none", "l1", "l2") if x in t["V"]["depth"]]
    lines = [_ablation("V", t, full, losses, LOSS_COLUMN.get)]
    if t.get("epochs"):
        lines += ["", f"GAN retrains of {t['epochs']} epochs each."]
    return lines


def table_vi(t: dict, full: dict) -> list[str]:
    ds = sorted(t["VI"]["depth"])
    return [_ablation("VI", t, full, ds, lambda d: f"d={t['VI_d'][d]} (paper {d})")]


def table_vii(t: dict, full: dict) -> list[str]:
    ratios = sorted(t["VII"]["input"])
    rows = ["input"] + _model_rows(t["VII"])
    return [
        _grid(
            t["VII"],
            PAPER["VII"],
            rows,
            ratios,
            lambda m: "Input" if m == "input" else _model_label(m),
            _ratio,
            ".2f",
        ),
        "",
        "![Fig. 8: confusion matrix of DPCG-Net at 80% missing](classification/fig8_confusion.png)",
    ]


# One renderer per table: (our tables, the full-cloud rows) -> its section's lines.
RENDERERS = {
    "I": table_i,
    "II": table_ii,
    "III": table_iii,
    "IV": table_iv,
    "V": table_v,
    "VI": table_vi,
    "VII": table_vii,
}

INTRO = (
    "Every cell is **ours / paper**. Our numbers come from this repository's runs of the "
    "preset above on its own data (by default the embedded synthetic benchmark and synthetic "
    "KITTI-format scans, not ShapeNet/KITTI), so absolute values are not comparable with the "
    "paper's; the claims below compare models within our runs. EMD is x10 as in the paper. "
    "The verdicts are computed from the numbers by `experiments/reproduce.py`; "
    "each is also checked against the paper's own tables (last column)."
)


def _claims_table(verdicts: dict, at_full: dict, paper_verdicts: dict) -> list[str]:
    lines = [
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
        for k, v in at_full.items()
    ]
    return lines


def _notes(key: str, found: dict, full: dict) -> list[str]:
    """The sentences under a rendered table: its EMD, its full-cloud rows, the retrains."""
    lines = []
    source = found.get(EMD_SOURCE.get(key, ""))
    if source and (key != "IV" or source.get("fidelity")):
        lines += ["", emd_line(source.get("emd"), fidelity=key == "IV")]
    if key == "IV" and key in full:
        lines += ["", fidelity_line(full["IV"], source.get("fidelity") if source else None)]
    elif key in full:
        lines += ["", full_line(found[FULL])]
        if key in ("V", "VI") and (note := retrain_line(found, key)):
            lines += ["", note]
    if key in ("V", "VI") and (note := spread_line(found)):
        lines += ["", note]
    return lines


def report(found: dict, preset: str) -> tuple[str, dict]:
    """(REPORT.md text, {table: (verdict, detail)}; "I@full", "II@full", "V@full",
    "VI@full": the claims on the 16384-point rows, where scored)."""
    t, full = ours(found), ours_full(found)
    verdicts = claims(t)
    at_full = full_claims(full, (found.get(FULL) or {}).get("default_chunk"))
    lines = [f"# Reproduction report (preset `{preset}`)", "", INTRO, "", "## Claims", ""]
    lines += _claims_table(verdicts, at_full, claims(PAPER)) + [""]
    if found.get(CURVES):
        lines += budget_section(found[CURVES]) + [""]
    for key, heading in HEADINGS.items():
        lines += [f"## {heading}", ""]
        if key in t:
            lines += RENDERERS[key](t, full) + _notes(key, found, full)
        else:
            lines += ["Not run yet: `python -m experiments.reproduce` runs it."]
        lines += ["", f"Claim: {CLAIM_TEXT[key]}: **{verdicts[key][0]}** ({verdicts[key][1]}).", ""]
    lines += [
        "Per-experiment details (notes, CD, per-pair errors): `"
        + "`, `".join(f"{n}/table.md" for n in EXPERIMENTS + ((FULL,) if full else ()))
        + "`."
    ]
    return "\n".join(lines) + "\n", verdicts | {k + FULL_TAG: v for k, v in at_full.items()}


def budget_section(res: dict) -> list[str]:
    """The report's section on the encoder-decoders' training (`experiments.curves`): the
    budget, the recipe, each model's samples and wall time, and which is still improving."""
    from experiments.curves import FIGURE, table

    budget = sorted(set(res["budget"].values()))
    same = f"{budget[0]:,} samples each" if len(budget) == 1 else "unequal budgets"
    still = [registry.LABELS[m] for m, r in res["runs"].items() if not r["flattening"]["flat"]]
    rule = res["rule"]
    return [
        "## Training budget",
        "",
        f"The encoder-decoders of Tables I-III trained on one recipe, {same}: {res['recipe']}.",
        "",
        table(res["runs"]),
        "",
        f"Samples and wall time are read from each run (its last step times its batch; the loop's "
        f"logged time, validation included). Validation EMD x10 on {res['n_val']} validation "
        f"shapes ({res['eval_points']}-point subsets), the better of raw and EMA parameters. "
        f"A model has flattened when over the last {100 * rule['window']:g} % of its steps its "
        f"validation EMD improves by under {100 * rule['tolerance']:g} %: "
        + (
            f"**still improving: {', '.join(still)}**; its rows below rank a model not yet "
            "converged."
            if still
            else "every model has."
        ),
        "",
        f"![validation EMD against samples seen, every model]({CURVES}/{FIGURE})",
    ]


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
    """Writes REPORT.md and report.json (the verdicts) into `out` from its results."""
    found = load_results(out)
    text, verdicts = report(found, preset)
    out.mkdir(parents=True, exist_ok=True)
    (out / "REPORT.md").write_text(text)
    record = {"preset": preset, "claims": verdicts}
    if found.get(CURVES):  # the encoder-decoders' samples seen and wall seconds, from the runs
        record["budget"] = found[CURVES]["budget"]
        record["wall_s"] = {m: r["wall_s"] for m, r in found[CURVES]["runs"].items()}
    (out / "report.json").write_text(json.dumps(record, indent=2))
    return out / "REPORT.md"
