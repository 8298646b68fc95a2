"""Machinery shared by both training pipelines: checkpoints, metrics log, progress, curves.

Each pipeline (`ed.py`, `gan.py`) owns its model, loss and update step; everything about
running a step loop safely lives here once: orbax checkpoints (keep the last k and the best
by a validation metric, config beside the weights), resume, Ctrl-C saving, JSONL metrics,
a tqdm bar and `curves.png`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import pathlib
import signal
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterator

import jax
import numpy as np
import orbax.checkpoint as ocp
from tqdm.auto import tqdm

PyTree = Any


# ---------------------------------------------------------------------------------------------
# Compilation counting (optax's idea): a shape change must not recompile every step.


@contextlib.contextmanager
def count_compilations() -> Iterator[list[str]]:
    """Collects the names of functions jax compiles inside the block.

    Yields a list that fills with one entry per XLA compilation.
    """
    names: list[str] = []
    prefix = "Finished XLA compilation of "

    class _Handler(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            msg = record.getMessage()
            if msg.startswith(prefix):
                names.append(msg[len(prefix) :].split(" in ")[0])

    handler = _Handler(level=logging.WARNING)
    logger = logging.getLogger("jax")
    logger.addHandler(handler)
    try:
        with jax.log_compiles(True):
            yield names
    finally:
        logger.removeHandler(handler)


# ---------------------------------------------------------------------------------------------
# Checkpoints.


@dataclass
class Checkpoints:
    """Two orbax managers in one workdir: `checkpoints/` keeps the last k steps, `best/` the
    single best step by a validation metric (lower is better)."""

    workdir: pathlib.Path
    keep: int = 3

    def __post_init__(self):
        self.workdir = pathlib.Path(self.workdir).absolute()
        self.workdir.mkdir(parents=True, exist_ok=True)
        # Synchronous saves: a run interrupted right after `save` must find the files there.
        self.latest = ocp.CheckpointManager(
            self.workdir / "checkpoints",
            options=ocp.CheckpointManagerOptions(max_to_keep=self.keep, enable_async_checkpointing=False),
            item_names=("state", "meta"),
        )
        self.best = ocp.CheckpointManager(
            self.workdir / "best",
            options=ocp.CheckpointManagerOptions(
                max_to_keep=1,
                best_fn=lambda m: m["score"],
                best_mode="min",
                keep_checkpoints_without_metrics=False,
                enable_async_checkpointing=False,
            ),
            item_names=("state", "meta"),
        )

    def save(self, step: int, state: PyTree, meta: dict, *, force: bool = False) -> None:
        if step in self.latest.all_steps():
            return
        self.latest.save(
            step,
            args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
            force=force,
        )

    def save_best(self, step: int, state: PyTree, meta: dict, score: float) -> None:
        if step in self.best.all_steps():
            return
        self.best.save(
            step,
            args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
            metrics={"score": float(score)},
            force=True,
        )

    def latest_step(self) -> int | None:
        return self.latest.latest_step()

    def restore(self, target: PyTree, *, which: str = "latest", step: int | None = None) -> tuple[PyTree, dict]:
        """Restores into the structure of `target` (a state or its abstract shape tree)."""
        mngr = self.latest if which == "latest" else self.best
        if step is None:
            step = mngr.latest_step() if which == "latest" else mngr.best_step()
        if step is None:
            raise FileNotFoundError(f"no {which} checkpoint in {self.workdir}")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target)
        out = mngr.restore(
            step,
            args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()),
        )
        return out["state"], dict(out["meta"])

    def close(self) -> None:
        self.latest.wait_until_finished()
        self.best.wait_until_finished()
        self.latest.close()
        self.best.close()


def resume(workdir: str | pathlib.Path, state: PyTree, keep: int, desc: str = "") -> tuple["Checkpoints", PyTree, int]:
    """Opens `workdir`'s checkpoints and restores the latest one into `state`'s structure.

    Returns (checkpoints, state, start step); a fresh run returns `state` itself and step 0.
    """
    ckpts = Checkpoints(workdir, keep=keep)
    if ckpts.latest_step() is None:
        return ckpts, state, 0
    state, _ = ckpts.restore(state)
    start = int(state.step)
    if desc:
        print(f"[{desc}] resuming from step {start} in {workdir}")
    return ckpts, state, start


def has_checkpoint(workdir: str | pathlib.Path) -> bool:
    path = pathlib.Path(workdir) / "checkpoints"
    return path.exists() and any(p.name.isdigit() for p in path.iterdir())


# ---------------------------------------------------------------------------------------------
# Metrics log.


class MetricsLog:
    """Append-only JSONL of `{"step", "split", ...}` rows. On resume, rows past the restored step
    are dropped, so an interrupted and resumed run logs each step once."""

    def __init__(self, path: pathlib.Path, resume_step: int = 0):
        self.path = pathlib.Path(path)
        rows = read_metrics(self.path) if self.path.exists() else []
        kept = [r for r in rows if r.get("step", 0) <= resume_step]
        with open(self.path, "w") as f:
            for r in kept:
                f.write(json.dumps(r) + "\n")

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


def read_metrics(path: str | pathlib.Path) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def plot_curves(metrics_path: pathlib.Path, out: pathlib.Path, keys: dict[str, list[str]]) -> None:
    """One panel per split: `keys = {"train": ["loss", ...], "val": ["emd_x10", ...]}`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(metrics_path)
    fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 3.5), squeeze=False)
    for ax, (split, names) in zip(axes[0], keys.items()):
        for name in names:
            pts = [(r["step"], r[name]) for r in rows if r["split"] == split and isinstance(r.get(name), (int, float))]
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


# ---------------------------------------------------------------------------------------------
# The step loop.


@dataclass
class LoopSpec:
    """What a pipeline hands to `run_loop`."""

    num_steps: int
    batch_size: int
    ckpt_every: int
    eval_every: int
    meta: dict  # saved with every checkpoint (the config, the preset name)
    postfix: Callable[[dict], dict]  # metrics -> what the progress bar shows
    desc: str = "train"


def run_loop(
    spec: LoopSpec,
    state: PyTree,
    start_step: int,
    step_fn: Callable[[PyTree, Any], tuple[PyTree, dict]],
    batches: Iterator[Any],
    evaluate: Callable[[PyTree, int], tuple[dict, float]],
    ckpts: Checkpoints,
    log: MetricsLog,
) -> PyTree:
    """Runs steps `start_step .. spec.num_steps`, evaluating, logging and checkpointing.

    `evaluate(state, step) -> (metrics, score)` where lower score is better. A KeyboardInterrupt
    saves the current state before it propagates, so re-running the same command resumes.
    """
    step = start_step
    bar = tqdm(total=spec.num_steps, initial=step, desc=spec.desc, dynamic_ncols=True)
    restore_sigterm = _sigterm_as_interrupt()
    t_last, n_last = time.perf_counter(), step
    try:
        while step < spec.num_steps:
            batch = next(batches)
            state, metrics = step_fn(state, batch)
            step += 1
            if step % 10 == 0 or step == spec.num_steps:
                metrics = jax.device_get(metrics)
                now = time.perf_counter()
                rate = (step - n_last) * spec.batch_size / max(now - t_last, 1e-9)
                t_last, n_last = now, step
                log.write(step, "train", dict(metrics, samples_per_s=rate))
                bar.set_postfix(dict(spec.postfix(metrics), **{"samples/s": f"{rate:.1f}"}))
            bar.update(1)
            if step % spec.eval_every == 0 or step == spec.num_steps:
                values, score = evaluate(state, step)
                log.write(step, "val", values)
                ckpts.save_best(step, state, spec.meta, score)
                bar.write(f"[{spec.desc}] step {step}: " + ", ".join(f"{k}={_fmt(v)}" for k, v in values.items() if not isinstance(v, dict)))
            if step % spec.ckpt_every == 0 or step == spec.num_steps:
                ckpts.save(step, state, spec.meta)
    except KeyboardInterrupt:
        bar.write(f"[{spec.desc}] interrupted at step {step}: saving a checkpoint before exit")
        ckpts.save(step, state, spec.meta, force=True)
        ckpts.close()
        raise
    finally:
        bar.close()
        restore_sigterm()
    return state


def _sigterm_as_interrupt() -> Callable[[], None]:
    """SIGTERM (a `kill`, a scheduler's preemption) saves and exits like Ctrl-C does."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, handler)
    return lambda: signal.signal(signal.SIGTERM, old)


def _fmt(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)
