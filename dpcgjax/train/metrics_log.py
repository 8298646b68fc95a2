"""The metrics log of a run (JSONL, one record a line) and its curves figure."""

from __future__ import annotations

import json
import pathlib
import sys
import time
from typing import Any

import jax
import numpy as np

from dpcgjax.train.checkpoints import write_text_atomic

PyTree = Any


class MetricsLog:
    """Append-only JSONL of `{"step", "split", ...}` rows. On resume, rows past the restored step
    are dropped, so an interrupted and resumed run logs each step once; a torn last line (a
    crash in the middle of a write) is dropped with a warning."""

    def __init__(self, path: pathlib.Path, resume_step: int = 0):
        self.path = pathlib.Path(path)
        rows = read_metrics(self.path, drop_torn=True) if self.path.exists() else []
        kept = [r for r in rows if r.get("step", 0) <= resume_step]
        # a crash here keeps the old log whole; a link planted there is replaced, not followed
        write_text_atomic(self.path, "".join(json.dumps(r) + "\n" for r in kept))

    def write(self, step: int, split: str, values: dict) -> None:
        row = {"step": int(step), "split": split, "time": time.time()}
        row.update({k: _to_py(v) for k, v in values.items()})
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")


def _to_py(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _to_py(x) for k, x in v.items()}
    if isinstance(v, (np.ndarray, jax.Array)) and np.ndim(v) == 0:
        return float(v)
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


def read_metrics(path: str | pathlib.Path, *, drop_torn: bool = False) -> list[dict]:
    """The rows of a metrics JSONL file.

    Raises:
      ValueError: a line is not a JSON object (naming the file and line). With `drop_torn`, a
        bad last line is dropped with a warning on stderr instead.
    """
    lines = pathlib.Path(path).read_text().splitlines()
    last = max((i for i, line in enumerate(lines) if line.strip()), default=-1)
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            if not isinstance(row, dict):
                raise ValueError("not an object")
        except ValueError as e:
            if drop_torn and i == last:
                print(
                    f"[metrics] {path}: dropped a torn last line {i + 1} (a write cut short)",
                    file=sys.stderr,
                )
                break
            raise ValueError(
                f"{path}: line {i + 1} is not a JSON row ({e}); the metrics log is damaged"
            ) from None
        rows.append(row)
    return rows


def plot_curves(metrics_path: pathlib.Path, out: pathlib.Path, keys: dict[str, list[str]]) -> None:
    """One panel per split: `keys = {"train": ["loss", ...], "val": ["emd_x10", ...]}`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(metrics_path)
    fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 3.5), squeeze=False)
    for ax, (split, names) in zip(axes[0], keys.items()):
        for name in names:
            pts = [
                (r["step"], r[name])
                for r in rows
                if r["split"] == split and isinstance(r.get(name), (int, float))
            ]
            if pts:
                s, v = zip(*pts)
                ax.plot(s, v, label=name)
        ax.set_title(split)
        ax.set_xlabel("step")
        ax.set_yscale("log")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
