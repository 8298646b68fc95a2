"""The paper's qualitative claims as pure functions of plain numbers, so the paper's own
tables (`experiments.paper.PAPER`) can be checked with them as well as ours. Each returns
(verdict, detail), the verdict one of HOLDS, PARTLY, FAILS, MISSING.
"""

from __future__ import annotations

import numpy as np

from experiments import registry
from experiments.paper import LOSS_SHORT, PAPER_D

HOLDS, PARTLY, FAILS, MISSING = "holds", "partly holds", "does not hold", "not measured"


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


def mean_of(d: dict | None) -> float | None:
    """A row's mean: its "mean" entry, else the mean of its values (None for no row)."""
    if not d:
        return None
    return d["mean"] if "mean" in d else float(np.mean(list(d.values())))


def claims(t: dict) -> dict[str, tuple[str, str]]:
    """One (verdict, detail) per table, from tables in PAPER's layout (ours or PAPER itself)."""
    ii, vii, iv = t.get("II", {}), t.get("VII", {}), t.get("IV", {})
    return {
        "I": claim_comparable(
            mean_of(t.get("I", {}).get("ned")), mean_of(t.get("I", {}).get("dpcg"))
        ),
        "II": claim_gain_grows(ii.get("ned", {}), ii.get("dpcg", {})),
        "III": claim_lowest({m: mean_of(v) for m, v in t.get("III", {}).items()}),
        "IV": claim_cuts_error(iv.get("partial", {}), iv.get("dpcg", {})),
        "V": claim_best(t.get("V", {}), "l1", lambda k: LOSS_SHORT.get(k, k)),
        "VI": claim_best(t.get("VI", {}), PAPER_D, lambda k: f"d={t.get('VI_d', {}).get(k, k)}"),
        "VII": claim_beats_input(vii.get("input", {}), vii.get("dpcg", {})),
    }
