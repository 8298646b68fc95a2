"""The figures of docs/usage.md: one scan completed as a user would meet it, case by case.

    .venv/bin/python examples/usage_figures.py                      # -> docs/figures/usage-*.png
    .venv/bin/python examples/usage_figures.py --scan examples/scans/chair.pcd --out /tmp/fig

Cases (each a PNG of the input beside its completion, and a line on stdout):

- ``normalised``: the scan as PCN ships it (centred, inside [-0.5, 0.5]^3, +y up): completed
  as it is (normalisation ``none``).
- ``bbox``: the same scan in a sensor's frame, in metres and far from the origin: centred at
  its bounding-box centre, scaled to a longest side of 0.8, completed, and mapped back
  (normalisation ``bbox``); drawn in the training frame so that it compares with the first.
- ``wrong-orientation``: the scan turned +z up (a common LiDAR convention) and completed as
  given: the completer does not rotate, so the model sees an object lying on its side.
- ``keep-input``: the first case with ``keep_input=True``: the scan's own points replace their
  nearest completion points.

Each line reports the normalisation applied and how far the scan's points lie from the
completion (median and 95th percentile of nearest distances, in the training frame).
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np
from scipy.spatial import cKDTree

import dpcgjax
from dpcgjax.api import normalize
from dpcgjax.viz import plot_clouds

# The scan in a sensor's frame: 4.5 m long (a car), 12 m ahead, 1.7 m below the sensor.
SENSOR_SCALE = 4.5
SENSOR_OFFSET = np.array([12.0, -1.7, 30.0], np.float32)
# +y up -> +z up: a -90 degree turn about x.
Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], np.float32)
CASES = ("normalised", "bbox", "wrong-orientation", "keep-input")


def cases(scan: np.ndarray) -> dict[str, tuple[np.ndarray, bool]]:
    """Each case's input cloud and whether the scan's points are kept in its completion."""
    return {
        "normalised": (scan, False),
        "bbox": (scan * SENSOR_SCALE + SENSOR_OFFSET, False),
        "wrong-orientation": (scan @ Z_UP.T, False),
        "keep-input": (scan, True),
    }


def distances(scan: np.ndarray, completion: np.ndarray) -> tuple[float, float]:
    """Median and 95th percentile of each scan point's distance to the completion."""
    d, _ = cKDTree(completion).query(scan)
    return float(np.median(d)), float(np.percentile(d, 95))


def main(argv=None) -> dict[str, dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scan", default="examples/scans/car.pcd", help="a PCN-normalised, +y-up scan")
    p.add_argument("--weights", default="cpu-long", help="shipped weights name or .npz path")
    p.add_argument("--model", default="dpcg", choices=("dpcg", "ned"))
    p.add_argument("--out", default="docs/figures", help="folder for usage-<case>.png")
    p.add_argument("--cases", default=",".join(CASES), help="comma-separated subset of cases")
    args = p.parse_args(argv)
    chosen = [c for c in args.cases.split(",") if c]
    unknown = sorted(set(chosen) - set(CASES))
    if unknown:
        p.error(f"unknown case(s) {', '.join(unknown)}; choose from {', '.join(CASES)}")

    scan = dpcgjax.read_points(args.scan)
    completer = dpcgjax.load(args.weights, model=args.model)
    out = pathlib.Path(args.out)
    report = {}
    for name, (cloud, keep) in cases(scan).items():
        if name not in chosen:
            continue
        (completion,), (frame,) = completer.complete_with_frames([cloud], keep_input=keep)
        # Both clouds drawn in the frame the model saw (the bbox case's own frame is metres).
        shown_in, _ = normalize(cloud, "none" if frame.mode == "none" else "bbox")
        shown_out = (completion - frame.center) / frame.scale
        median, p95 = distances(shown_in, shown_out)
        path = plot_clouds(
            [[shown_in, shown_out]],
            [
                [
                    f"input: {name} ({len(cloud)} pts)",
                    f"{args.model}, normalisation {frame.mode}{', input kept' if keep else ''}",
                ]
            ],
            out / f"usage-{name}.png",
            panel_size=3.0,
        )
        report[name] = {"mode": frame.mode, "median": median, "p95": p95, "figure": str(path)}
        print(
            f"{name:18s} normalisation {frame.mode:4s}  scan to completion: median {median:.4f}, "
            f"95 % {p95:.4f}  -> {path}"
        )
    return report


if __name__ == "__main__":
    main()
