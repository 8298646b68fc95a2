"""Validation error against the training compute spent, one line per lineage of shipped weights.

    python -m experiments.cost_curve [--lineage results/learning_curve.md]
        [--run runs/ed-cpu-fast-2 --run runs/ed-cpu-fast-3] [--cores 2] [--out results]

The first lineage is the one `experiments.learning_curve` recorded: its markdown holds each
stage's best checkpoint scored on one set of validation items, and each stage's wall time. Each
`--run` continues the lineage after it, in order (`--init-from` the one before, with
`--start-step`), and its own validation rows must be on the same items (the same data, `n_val`
and seed). A run that starts at a later step than the one before it ended leaves steps with no
log: their wall time is estimated at the run's own median step time, and drawn dashed.

Core-hours are wall hours times `--cores`. Writes results/learning_curve.png and
results/cost_curve.md.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import re
import sys

import numpy as np

from dpcgjax.train import loop
from dpcgjax.train.states import selection_score
from experiments import registry
from experiments.learning_curve import PAUSE_S, wall_seconds

# a row of learning_curve.md's tables: | weights | step | samples seen | wall h | EMD | CD-L1 |
_ROW = re.compile(r"^\| [^|]+ \| [^|]+ \| \d+ \| [^|]+ \|")


def _table_rows(block: str) -> list[dict]:
    """The rows of the markdown tables in `block`: name, step, samples, wall_h (None for "-"),
    emd_x10, cd_l1_x1e3."""
    rows = []
    for line in block.splitlines():
        if _ROW.match(line) is None:
            continue
        cells = [c.strip() for c in line.strip("|").split("|")]
        wall = cells[3]
        rows.append(
            {
                "name": cells[0],
                "samples": int(cells[2]),
                "wall_h": None if wall == "-" else float(wall),
                "emd_x10": float(cells[4]),
                "cd_l1_x1e3": float(cells[5]),
            }
        )
    return rows


def lineage_points(text: str) -> list[dict]:
    """Points {name, samples, wall_h (cumulative), emd_x10, cd_l1_x1e3} of the lineage that
    `experiments.learning_curve` wrote as `text`: its start, its first run's validation rows,
    then each later stage's best checkpoint at the wall time of that stage's end."""
    first, *stages = re.split(r"^## Then ", text, flags=re.M)
    rows = _table_rows(first)
    start, own = rows[0], rows[1:]
    points = [{**start, "wall_h": 0.0}, *own]
    spent = max((r["wall_h"] for r in own), default=0.0)
    for stage in stages:
        on_items, _, own_block = stage.partition("Its own validation rows")
        best = next(r for r in _table_rows(on_items) if r["name"].endswith(" best"))
        spent += max(r["wall_h"] for r in _table_rows(own_block))
        points.append({**best, "wall_h": spent})
    return points


def served(row: dict) -> tuple[float, float]:
    """(EMD x10, CD-L1 x1e3) of the parameters a validation row's checkpoint serves: the EMA's
    where its EMD is the lower (`states.served_params`' rule)."""
    if selection_score(row) < row["emd_x10"]:
        return row["ema_emd_x10"], row["ema_cd_l1_x1e3"]
    return row["emd_x10"], row["cd_l1_x1e3"]


def median_step_s(rows: list[dict]) -> float:
    """The median seconds per step between consecutive training rows (pauses left out, as
    `wall_seconds` does)."""
    train = [r for r in rows if r["split"] == "train"]
    per_step = [
        (b["time"] - a["time"]) / (b["step"] - a["step"])
        for a, b in zip(train, train[1:])
        if b["step"] > a["step"] and b["time"] - a["time"] < PAUSE_S
    ]
    if not per_step:
        raise ValueError("the run's log has no two consecutive training rows")
    return float(np.median(per_step))


def run_points(run: pathlib.Path, begin: dict, last_step: int) -> tuple[list[dict], dict | None]:
    """(the run's validation points after `begin`, the estimated unlogged span or None). `begin`
    is the point where the stage before it ended, at step `last_step` of the plan."""
    cfg = json.loads((run / "config.json").read_text())
    rows = loop.read_metrics(run / "metrics.jsonl", drop_torn=True)
    start = int(cfg.get("start_step") or 0)
    wall_h, gap = begin["wall_h"], None
    if start > last_step:
        step_s = median_step_s(rows)
        wall_h += (start - last_step) * step_s / 3600
        gap = {"steps": (last_step, start), "wall_h": wall_h - begin["wall_h"], "step_s": step_s}
    t = wall_seconds(rows)
    points = []
    for r in rows:
        if r["split"] != "val":
            continue
        emd, cd = served(r)
        points.append(
            {
                "name": run.name,
                "step": r["step"],
                "samples": begin["samples"] + (r["step"] - last_step) * cfg["batch_size"],
                "wall_h": wall_h + t.get(r["step"], 0.0) / 3600,
                "emd_x10": emd,
                "cd_l1_x1e3": cd,
            }
        )
    return points, gap


def plot(
    lines: list[tuple[str | None, list[dict], str]], n_val: int, cores: int, path: pathlib.Path
) -> None:
    """lines: (label or None, points, matplotlib format); x is core-hours."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, key, label in zip(axes, ("emd_x10", "cd_l1_x1e3"), ("EMD x10", "CD-L1 x1e3")):
        for name, pts, fmt in lines:
            x = [cores * p["wall_h"] for p in pts]
            ax.plot(x, [p[key] for p in pts], fmt, label=name, markersize=4)
        ax.set(
            xlabel=f"core-hours after the cpu weights ({cores} cores)",
            title=f"validation {label} ({n_val} shapes)",
        )
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def table(points: list[dict], cores: int) -> list[str]:
    out = [
        "| weights | samples seen | core-hours | EMD x10 | CD-L1 x1e3 |",
        "|---|---|---|---|---|",
    ]
    for p in points:
        name = p["name"] + (f" step {p['step']}" if "step" in p else "")
        out.append(
            f"| {name} | {p['samples']} | {cores * p['wall_h']:.2f} | {p['emd_x10']:.4f} | "
            f"{p['cd_l1_x1e3']:.2f} |"
        )
    return out


def run(args) -> None:
    text = pathlib.Path(args.lineage).read_text()
    old = lineage_points(text)
    n_val = int(re.search(r"\((\d+) validation shapes", text).group(1))
    lines = [(args.lineage_name, old, "o-C0")]
    md = [
        "# Validation error against training compute",
        "",
        f"`{' '.join(args.command)}`",
        "",
        f"Core-hours are wall hours of training times {args.cores}, counted from the shipped "
        "`cpu` weights; each point is validated on the same items.",
        "",
        f"## {args.lineage_name} (from `{args.lineage}`)",
        "",
        *table(old, args.cores),
    ]
    begin, last_step = old[-1], 0
    segments, new = [[old[-1]]], []
    for stage in (pathlib.Path(r) for r in args.run):
        points, gap = run_points(stage, begin, last_step)
        if gap is not None:
            # the unlogged steps: one dotted line to the run's first validation
            first, last = gap["steps"]
            label = f"steps {first}-{last}: no log, time estimated"
            lines.append((label, [begin, points[0]], "k:"))
            segments.append([])
            md += [
                "",
                f"`{stage.name}` starts at step {last}; steps {first}-{last} before it have no "
                f"log, and their {args.cores * gap['wall_h']:.2f} core-hours are estimated at "
                f"`{stage.name}`'s median step time ({gap['step_s']:.1f} s).",
            ]
        segments[-1] += points
        new += points
        begin, last_step = points[-1], points[-1]["step"]
    for i, seg in enumerate(s for s in segments if len(s) > 1):
        lines.append((args.run_name if i == 0 else None, seg, "s-C1"))
    if new:
        md += ["", f"## {args.run_name}", "", *table(new, args.cores)]
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plot(lines, n_val, args.cores, out / "learning_curve.png")
    (out / "cost_curve.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


def build_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--lineage", default="results/learning_curve.md")
    p.add_argument("--lineage-name", default="cpu-long lineage")
    p.add_argument(
        "--run", action="append", default=[], help="a later stage (repeatable, in order)"
    )
    p.add_argument("--run-name", default="cpu-fast lineage")
    p.add_argument("--cores", type=loop.positive_int, default=2, help="cores the runs used")
    p.add_argument("--out", default="results")
    args = p.parse_args(argv)
    # the command line the table records
    args.command = ["python -m experiments.cost_curve", *(sys.argv[1:] if argv is None else argv)]
    return args


def main(argv=None) -> None:
    registry.cli(run, build_args, argv)


if __name__ == "__main__":
    main()
