"""summary.json and table.md, from whatever records the stages have written so far."""

from __future__ import annotations

import pathlib

from benchmarks.device.checks import TOL, TOL_DEFAULT
from benchmarks.device.plan import now_s, read_json, settings


def collect(plan: dict, parts: pathlib.Path) -> dict:
    stages = {}
    for name in plan["stages"]:
        stages[name] = read_json(parts / f"{name}.json") or {"status": "not run"}
    jax_env = read_json(parts / "jax.json")
    if jax_env and "setup" in stages:
        stages["setup"]["jax"] = jax_env
    summary = {
        "commit": plan["commit"],
        "started": plan["started"],
        "budget_s": plan["budget_s"],
        "wall_s": round(now_s() - plan["t0"], 1),
        "dry_run": plan["dry_run"],
        "preset": settings(plan["dry_run"])["preset"],
        "stages": stages,
    }
    summary["bars"] = bars(stages)
    return summary


def first_step(stages: dict) -> dict | None:
    steps = stages.get("speed", {}).get("steps") or []
    return next(
        (r for r in steps if r["precision"] == "float32" and "largest_batch" not in r), None
    )


def bars(stages: dict) -> dict:
    """The issue's bars: a GPU name, the step's samples/s and MFU, GPU = CPU within tolerance."""
    gpus = stages.get("setup", {}).get("gpus") or []
    step = first_step(stages)
    check = stages.get("correctness", {})
    return {
        "gpu_name": gpus[0]["name"] if gpus else None,
        "step_samples_per_s": step["samples_per_s"] if step else None,
        "step_mfu_model": step["mfu_model"] if step else None,
        "gpu_equals_cpu_within_tolerance": check.get("passed"),
    }


def fmt(v, spec: str = ".3g") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


EMD_LINE = (
    "\nCertified EMD, {points} points: {value:.5f} in [{lower:.5f}, {upper:.5f}], "
    "{first_call_s} s first call, {second_call_s} s second"
)


def format_table(summary: dict) -> str:
    st = summary["stages"]
    setup = st.get("setup", {})
    gpus = setup.get("gpus") or []
    gpu = gpus[0]["name"] if gpus else "no GPU"
    kind = "dry run on the CPU" if summary["dry_run"] else gpu
    lines = [
        f"# Device run: {kind}, preset {summary['preset']}",
        "",
        f"Commit {summary['commit']}, started {summary['started']}, budget "
        f"{summary['budget_s']:.0f} s, wall {summary['wall_s']:.0f} s.",
    ]
    if gpus:
        g = gpus[0]
        lines.append(
            f"GPU {g['name']}, driver {g['driver']} (CUDA {setup.get('driver_cuda')}), "
            f"{g['memory_mib']} MiB; jax {setup.get('jax', {}).get('jax')}"
        )
    lines += ["", "| stage | status | seconds | notes |", "|---|---|---|---|"]
    for name, rec in st.items():
        notes = "; ".join([*rec.get("errors", []), *rec.get("skipped", [])])[:300]
        lines.append(
            f"| {name} | {rec.get('status')} | {fmt(rec.get('wall_s'), '.0f')} | {notes} |"
        )
    check = st.get("correctness", {})
    if check.get("ed") or check.get("gan") or check.get("chamfer"):
        lines += [
            "",
            f"## Correctness: {check.get('device')} against {check.get('reference')}",
            "",
            "| step | matmuls | loss rel. diff (worst) | grad rel. L2 | bar | ok |",
            "|---|---|---|---|---|---|",
        ]
        for what in ("ed", "gan"):
            for label, r in (check.get(what) or {}).items():
                worst = max((m["rel"] for m in r["metrics"].values()), default=None)
                tol = TOL if label == "highest" else TOL_DEFAULT
                bar = f"{tol['loss_rel']:g} / {tol['grad_rel']:g}"
                lines.append(
                    f"| {what.upper()} (batch {r['batch']}) | {label} | {fmt(worst, '.2e')} | "
                    f"{fmt(r['grad_rel_l2'], '.2e')} | {bar} | {r.get('passed')} |"
                )
        ch = check.get("chamfer")
        if ch:
            lines.append(
                f"| chamfer brute vs cKDTree ({ch['points']} pts) | - | {fmt(ch['rel'], '.2e')} | "
                f"excess {fmt(ch['max_excess_distance'], '.1e')} | "
                f"{TOL['chamfer_rel']:g} / {TOL['tie_abs']:g} | {ch['passed']} |"
            )
    sp = st.get("speed", {})
    if sp.get("peaks") or sp.get("steps"):
        peaks = ", ".join(f"{k} {v / 1e12:.1f}" for k, v in sp.get("peaks", {}).items())
        lines += ["", "## Speed", "", f"Matmul peaks (TFLOP/s): {peaks or '-'}"]
        if sp.get("mixed_precision"):
            lines.append(f"Mixed precision: {sp['mixed_precision']}")
        lines += [
            "",
            "| ED step | batch | samples/s | step ms (median) | MFU model | MFU xla | compile s |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in sp.get("steps", []):
            tag = " (largest)" if r.get("largest_batch") else ""
            lines.append(
                f"| {r['precision']}{tag} | {r['batch']} | {r['samples_per_s']:.2f} | "
                f"{1e3 * r['step_s']:.1f} | {r['mfu_model']:.1%} | {r['mfu_xla']:.1%} | "
                f"{r['compile_s']:.1f} |"
            )
        for r in sp.get("inference", []):
            lines.append(
                f"\nInference, one scan ({r['model']}, {r['n_input']} -> {r['n_dense']} points): "
                f"{1e3 * r['time_s']:.1f} ms (first call {r['first_call_s']:.1f} s)"
            )
        if sp.get("emd"):
            lines.append(EMD_LINE.format(**sp["emd"]))
    tr = st.get("train", {})
    if tr.get("step") is not None:
        v = tr.get("val") or {}
        lines += [
            "",
            "## Training",
            "",
            f"{tr.get('preset')} from {tr.get('start')}: {tr['step']} steps in "
            f"{fmt(tr.get('train_wall_s'), '.0f')} s, median {fmt(tr.get('samples_per_s_median'))} "
            f"samples/s; validation ({tr.get('n_val')} shapes) EMD x10 {fmt(v.get('emd_x10'))}, "
            f"CD-L1 x1e3 {fmt(v.get('cd_l1_x1e3'))}",
        ]
        for name, m in (tr.get("test") or {}).items():
            if isinstance(m, dict):
                lines.append(
                    f"- test split, {name}: EMD x10 {fmt(m.get('emd_x10'))}, CD-L1 x1e3 "
                    f"{fmt(m.get('cd_l1_x1e3'))}"
                )
    b = summary["bars"]
    lines += ["", "Bars: " + ", ".join(f"{k} = {fmt(v)}" for k, v in b.items()), ""]
    return "\n".join(lines)
