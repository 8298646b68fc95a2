"""One trainer for every pipeline: a task says what is trained, `run` runs it.

A task (`ed.EDTask`, `gan.GANTask`, `classifier.ClassifierTask`) gives its initial state, its
jitted step, its batches, its evaluation, the names of its curves and its summary. `run(task,
cfg, workdir)` does everything else once: the workdir lock and the config check
(`loop.open_run`), the data mesh (`sharding`), the step loop with its signals and time limit
(`loop.run_loop`), the checkpoints (closed here, however the run ends), `curves.png` and
`summary.json`.
"""

from __future__ import annotations

import json
import pathlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

from dpcgjax.train import loop, sharding
from dpcgjax.train.checkpoints import saved_steps

PyTree = Any
T = TypeVar("T")


@dataclass
class Plan:
    """What a task knows once its run is open and its data loaded."""

    state: PyTree  # the state to train on (restored, or new and maybe seeded from weights)
    start: int  # the step it is at
    num_steps: int  # the step the run ends at
    meta: dict  # saved with every checkpoint: {"kind": ..., "config": ..., ...}
    batch_rows: int  # rows of the sharded batch axis: a multiple of the devices
    batch_axis: int = 0  # the axis of a batch that the data mesh splits
    samples_per_step: int | None = None  # for the samples/s rate (None: batch_rows)


class Task(Protocol):
    """One training pipeline, as `run` drives it. `run` calls, in order: `sidecars`,
    `initial_state`, (the run opens) `setup`, `make_step`, `batches`, `evaluate` at each
    evaluation step, `postfix` for the progress bar, and `summary` once the loop ends."""

    kind: str  # the checkpoint meta's "kind"; the bar and messages say "train-<kind>"
    extends: tuple[str, ...]  # config fields a resume may grow (the run's length)
    curves: dict[str, list[str]]  # per split, the metrics drawn in curves.png ({}: no figure)
    # A run opened at this step or later whose summary.json exists is returned as it is, neither
    # trained nor evaluated again (None: a finished run is evaluated and summarised anew).
    reload_at: int | None

    def read_config(self, d: dict) -> Any: ...

    def sidecars(self, cfg: Any, workdir: pathlib.Path) -> dict[str, dict]: ...

    def initial_state(self, cfg: Any) -> PyTree: ...

    def setup(self, cfg: Any, state: PyTree, start: int) -> Plan: ...

    def make_step(self): ...

    def batches(self, start: int) -> Iterator[Any]: ...

    def evaluate(self, state: PyTree, step: int) -> tuple[dict, float]: ...

    def postfix(self, metrics: dict) -> dict: ...

    def summary(self, state: PyTree, wall_s: float) -> dict: ...


@dataclass
class Outcome:
    """A run's end: its state, its summary (as `summary.json` holds it) and whether it was
    reloaded (a finished run returned untouched, `Task.reload_at`)."""

    state: PyTree
    summary: dict
    reloaded: bool = False


def check_kind(workdir: pathlib.Path, kind: str) -> None:
    """Refuses, in one line naming what it holds, to train into a run of another kind (an ED
    command on a GAN run): its config would be read as this kind's and misreported."""
    if not loop.has_checkpoint(workdir):
        return
    try:
        held = loop.read_meta(workdir).get("kind")
    except Exception:  # a damaged checkpoint is explained when it is restored
        return
    if held in loop.RUN_KINDS and held != kind:
        raise ValueError(
            f"{workdir} holds {loop.RUN_KINDS[held]} run, not {loop.RUN_KINDS[kind]} run; "
            "pick another workdir"
        )


def run(
    task: Task,
    cfg: Any,
    workdir: str | pathlib.Path,
    *,
    time_limit_s: float | None = None,
) -> Outcome:
    """Trains (or resumes) `task` with config `cfg` in `workdir`.

    With `time_limit_s`, the loop stops once that many seconds of steps are spent (that step
    evaluated and saved) and the summary says `stopped`; calling again goes on. SIGTERM and
    Ctrl-C stop between steps with a checkpoint (`loop.Interrupted`).

    Raises:
      WorkdirInUse: another process trains in `workdir`.
      ValueError: the run there has other settings, or the batch does not split over the
        devices.
    """
    workdir = pathlib.Path(workdir)
    check_kind(workdir, task.kind)
    desc = f"train-{task.kind}"
    sidecars = task.sidecars(cfg, workdir)
    opened = loop.open_run(
        workdir,
        cfg,
        task.initial_state(cfg),
        read_config=task.read_config,
        extends=task.extends,
        sidecars=sidecars or None,
        desc=desc,
    )
    summary_path = workdir / "summary.json"
    try:
        if task.reload_at is not None and opened.start >= task.reload_at and summary_path.exists():
            return Outcome(opened.state, loop.read_json(summary_path), reloaded=True)
        plan = task.setup(cfg, opened.state, opened.start)
        mesh = sharding.data_mesh()
        sharding.check_batch_size(plan.batch_rows, mesh)
        state = sharding.replicate(plan.state, mesh)
        spec = loop.LoopSpec(
            num_steps=plan.num_steps,
            batch_size=plan.samples_per_step or plan.batch_rows,
            ckpt_every=cfg.ckpt_every,
            eval_every=cfg.eval_every,
            meta=plan.meta,
            postfix=task.postfix,
            desc=f"{desc}[{cfg.name}]",
            time_limit_s=time_limit_s,
        )
        batches = (
            sharding.shard_batch(b, mesh, axis=plan.batch_axis) for b in task.batches(plan.start)
        )
        t0 = time.perf_counter()
        state = loop.run_loop(
            spec,
            state,
            plan.start,
            task.make_step(),
            batches,
            task.evaluate,
            opened.ckpts,
            opened.log,
        )
        wall = time.perf_counter() - t0
        if task.curves:
            loop.plot_curves(workdir / "metrics.jsonl", workdir / "curves.png", task.curves)
        summary = task.summary(state, wall)
        step = int(state.step)
        if time_limit_s is not None and step < plan.num_steps:
            summary["stopped"] = f"time limit ({time_limit_s:g} s) at step {step}"
        loop.write_text_atomic(summary_path, json.dumps(summary, indent=2))
        return Outcome(state, summary)
    finally:
        opened.ckpts.close()  # the one close of a run's checkpoints; it releases the lock


def command(prog: str, workdir: str | pathlib.Path, body: Callable[[], T]) -> T:
    """A trainer's command line around `body`: the workdir's lock first (a busy workdir is
    reported before data or a model is built; `run` takes the lock over), then `body`, with the
    one-line errors and exit codes of `loop.cli`."""

    def locked() -> T:
        loop.lock_early(workdir)
        return body()

    return loop.cli(locked, workdir, prog)


def finished(workdir: str | pathlib.Path) -> bool:
    """Whether `workdir` holds a run that ended where its plan ends.

    A run stopped by its time limit (`summary.json` marked `stopped`) or interrupted (no
    summary) resumes instead. Where the config plans a step count, the last checkpoint must
    have reached it, so a summary left from before `--steps` grew does not count. A bare
    checkpoint with neither file (an imported run) is all there is, and counts.
    """
    workdir = pathlib.Path(workdir)
    steps = saved_steps(workdir)
    if not steps:
        return False
    summary_path, config_path = workdir / "summary.json", workdir / "config.json"
    if summary_path.exists() and "stopped" in loop.read_json(summary_path):
        return False
    planned = loop.read_json(config_path).get("num_steps") if config_path.exists() else None
    if planned is not None:
        return steps[-1] >= planned
    return summary_path.exists() or not config_path.exists()
