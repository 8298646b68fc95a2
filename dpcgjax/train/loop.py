"""The step loop shared by the training pipelines: opening a run, loading a finished one,
schedules, the loop itself and its progress.

`trainer.run` drives every pipeline (`ed.py`, `gan.py`, `classifier.py`) through these parts;
each pipeline owns only its model, loss, update step, data and evaluation. Here, once: opening
a run (lock the workdir, check the saved config, restore, only then write `config.json`),
loading a finished run, signals that stop between steps, a time limit and a tqdm bar. Its
parts have modules of their own, whose names import from here too: `checkpoints` (orbax
checkpoints: the last k steps and the best by a validation metric), `lock` (the workdir lock),
`metrics_log` (JSONL metrics, `curves.png`) and `dpcgjax.exits` (`cli`, the one-line errors of
every command line).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import pathlib
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import optax
from tqdm.auto import tqdm

# The command-line wrapper and its errors (standard library only); importable from here too.
from dpcgjax import config as C
from dpcgjax.exits import KNOWN_ERRORS as KNOWN_ERRORS
from dpcgjax.exits import Interrupted
from dpcgjax.exits import WorkdirInUse as WorkdirInUse
from dpcgjax.exits import cli as cli

# Checkpoints, the workdir lock and the metrics log have modules of their own; their names
# import from here too.
from dpcgjax.train.checkpoints import RUN_KINDS as RUN_KINDS
from dpcgjax.train.checkpoints import Checkpoints as Checkpoints
from dpcgjax.train.checkpoints import has_checkpoint as has_checkpoint
from dpcgjax.train.checkpoints import read_meta as read_meta
from dpcgjax.train.checkpoints import restore_or_explain as restore_or_explain
from dpcgjax.train.checkpoints import write_text_atomic as write_text_atomic
from dpcgjax.train.flags import count
from dpcgjax.train.lock import WorkdirLock as WorkdirLock
from dpcgjax.train.lock import lock_early as lock_early
from dpcgjax.train.metrics_log import MetricsLog as MetricsLog
from dpcgjax.train.metrics_log import plot_curves as plot_curves
from dpcgjax.train.metrics_log import read_metrics as read_metrics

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
# Opening and loading a run: one lock, one config check, then restore, then write.


def config_json(cfg: Any) -> str:
    """The `config.json` text of a frozen config dataclass (`config.dumps`, the one encoder of
    every run's config, imported runs' included)."""
    return C.dumps(cfg)


def read_json(path: pathlib.Path) -> Any:
    """A run's JSON file, or a one-line ValueError naming it."""
    try:
        return json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a readable JSON file ({type(e).__name__}: {e})") from None


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def changed_settings(
    saved: dict, wanted: dict, extends: Sequence[str] = ()
) -> list[tuple[str, Any, Any]]:
    """(dotted key, saved value, wanted value) of every setting that differs, except `extends`."""
    a, b = _flat(json.loads(json.dumps(saved))), _flat(json.loads(json.dumps(wanted)))
    keys = sorted(set(a) | set(b))
    return [(k, a.get(k), b.get(k)) for k in keys if k not in extends and a.get(k) != b.get(k)]


def check_resumable(
    workdir: pathlib.Path,
    cfg: Any,
    read_config: Callable[[dict], Any],
    extends: Sequence[str] = (),
    sidecars: dict[str, dict] | None = None,
) -> None:
    """Refuses (one-line ValueError naming the setting) to resume a run with settings that
    change what is trained. `extends` (e.g. the step count) may differ: they only lengthen it.

    `sidecars` are other JSON files of the run (`{"ed.json": {...}}`) held to the same rule.
    """
    path = workdir / "config.json"
    if not path.exists():
        return
    saved = C.to_dict(read_config(read_json(path)))
    changes = changed_settings(saved, C.to_dict(cfg), extends)
    for name, content in (sidecars or {}).items():
        side = workdir / name
        if side.exists():
            held = read_json(side)
            # a key the run does not record yet (written before it was recorded) is not compared
            changes += changed_settings(held, {k: v for k, v in content.items() if k in held})
    wanted = C.to_dict(cfg)
    for key in extends:  # counts may only grow: a shorter count would leave a longer run
        old, new = saved.get(key), wanted.get(key)
        if isinstance(old, int) and isinstance(new, int) and new < old:
            raise ValueError(
                f"{workdir} holds a run of {key} {old}; {key} {new} would shorten it ({key} may "
                "only grow on resume); pick another workdir for a shorter run"
            )
    if changes:
        key, old, new = changes[0]
        more = f" (and {len(changes) - 1} more)" if len(changes) > 1 else ""
        allowed = f"; only {', '.join(extends)} may change on resume" if extends else ""
        raise ValueError(
            f"{workdir} holds a run of another config: {key} is {old!r} there, {new!r} here{more}"
            f"{allowed}; pick another workdir or delete this one"
        )


@dataclass
class Run:
    """An opened run: its checkpoints (holding the workdir lock), restored state and log."""

    workdir: pathlib.Path
    ckpts: Checkpoints
    state: PyTree
    start: int
    log: MetricsLog


def open_run(
    workdir: str | pathlib.Path,
    cfg: Any,
    state: PyTree,
    *,
    read_config: Callable[[dict], Any],
    extends: Sequence[str] = (),
    sidecars: dict[str, dict] | None = None,
    desc: str = "",
) -> Run:
    """Opens a run for training: lock the workdir, check the saved config against `cfg`
    (`check_resumable`), restore the latest checkpoint into `state`'s structure, and only then
    write `config.json` (and the `sidecars`). A refused or failed open leaves the run as it was.

    Raises:
      WorkdirInUse: another process trains in `workdir`.
      ValueError: the run there has other settings, or its checkpoint does not fit `state`.
    """
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    lock = WorkdirLock(workdir)
    try:
        resuming = has_checkpoint(workdir)
        if resuming:
            check_resumable(workdir, cfg, read_config, extends, sidecars)
        ckpts = Checkpoints(workdir, keep=cfg.keep)
        start = 0
        if resuming:
            try:
                state = restore_or_explain(ckpts, state)
            except BaseException:
                ckpts.close()
                raise
            start = int(state.step)
            if desc:
                print(f"[{desc}] resuming from step {start} in {workdir}")
        # The log is read (a damaged line refused) before anything of the run is rewritten.
        log = MetricsLog(workdir / "metrics.jsonl", resume_step=start)
        write_text_atomic(workdir / "config.json", config_json(cfg))
        for name, content in (sidecars or {}).items():
            write_text_atomic(workdir / name, json.dumps(content))
    except BaseException:
        lock.release()
        raise
    ckpts.lock = lock
    return Run(workdir, ckpts, state, start, log)


def load_run(
    workdir: str | pathlib.Path,
    read_config: Callable[[dict], Any],
    make_state: Callable[[Any], PyTree],
    *,
    which: str = "best",
    what: str = "a training run",
    hint: str = "",
) -> tuple[PyTree, Any]:
    """(state, config) of a finished or interrupted run: the `which` ("best" or "latest")
    checkpoint, or the latest one where there is no best, restored into `make_state(config)`."""
    workdir = pathlib.Path(workdir)
    path = workdir / "config.json"
    if not path.exists():
        raise FileNotFoundError(
            f"{workdir} is not {what} (no config.json){'; ' + hint if hint else ''}"
        )
    try:  # a run of another kind is named before a model is built for it
        kind = read_meta(workdir).get("kind")
    except Exception:  # a damaged checkpoint is explained by the restore below
        kind = None
    named = {f"{k} run" for k in RUN_KINDS.values()}
    if kind in RUN_KINDS and what in named and f"{RUN_KINDS[kind]} run" != what:
        raise ValueError(f"{workdir} holds {RUN_KINDS[kind]} run, not {what}; name {what}")
    try:
        cfg = read_config(json.loads(path.read_text()))
    except (json.JSONDecodeError, TypeError, ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a readable config ({type(e).__name__}: {e})") from None
    ckpts = Checkpoints(workdir, keep=cfg.keep)
    try:
        try:
            state = restore_or_explain(ckpts, make_state(cfg), which, what)
        except FileNotFoundError:
            state = restore_or_explain(ckpts, make_state(cfg), "latest", what)
    finally:
        ckpts.close()
    return state, cfg


# ---------------------------------------------------------------------------------------------
# Schedules shared by the trainers.


def lr_schedule(
    lr: float,
    decay_steps: int,
    decay_rate: float,
    *,
    kind: str = "staircase",
    warmup_steps: int = 0,
    lr_min: float = 0.0,
) -> optax.Schedule:
    """The learning rate of every trainer, by `kind`:

    - "staircase" (PCN's and PointNet's): lr x decay_rate every decay_steps;
    - "cosine": a linear warm-up from 0 to lr over warmup_steps, then a cosine decay to lr_min
      at step decay_steps (decay_rate unused).
    """
    if kind == "cosine":
        return optax.warmup_cosine_decay_schedule(
            0.0, lr, max(warmup_steps, 1), max(decay_steps, warmup_steps + 1), lr_min
        )
    if kind != "staircase":
        raise ValueError(f"lr kind must be 'staircase' or 'cosine', got {kind!r}")
    return optax.exponential_decay(lr, decay_steps, decay_rate, staircase=True)


def continued_schedule(plan: optax.Schedule, start_step: int, rewarm_steps: int) -> optax.Schedule:
    """`plan` from its step `start_step` on, for a fresh optimiser (whose own count starts at 0)
    that continues a run from its weights: the plan's value at start_step + count, ramped up
    linearly over the first `rewarm_steps` counts. The ramp is there because a fresh Adam's
    first steps move every parameter by about the full learning rate, which sets trained
    weights back."""
    ramp = max(rewarm_steps, 1)
    return lambda count: plan(count + start_step) * jnp.minimum(1.0, (count + 1) / ramp)


# argparse type of a count (steps, epochs, sizes): an integer >= 1, else one line.
positive_int = count(1)


def steps_per_epoch(n_items: int, per_step: int) -> int:
    """Steps that show each of n_items once, per_step a step (at least 1: fewer items wrap)."""
    if per_step < 1:
        raise ValueError(f"items per step must be positive, got {per_step}")
    return max(1, n_items // per_step)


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
    # A run's wall budget for this call (seconds of the loop): once spent, the step is evaluated and
    # saved and the loop returns; re-running the same command goes on from there.
    time_limit_s: float | None = None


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
    """Runs steps `start_step .. spec.num_steps`, evaluating, logging and checkpointing. The
    caller closes `ckpts` (`trainer.run` does, however the loop ends).

    `evaluate(state, step) -> (metrics, score)` where lower score is better. SIGTERM and Ctrl-C
    only raise a flag; the loop acts on it between steps, once the step's validation row and
    checkpoints are written, then raises `Interrupted` (a KeyboardInterrupt), so re-running the
    same command resumes. A second Ctrl-C interrupts at once (and still saves what it can).
    """
    step = start_step
    bar = tqdm(total=spec.num_steps, initial=step, desc=spec.desc, dynamic_ncols=True)
    stop = _StopFlag()
    restore_signals = stop.install()
    t_last, n_last = time.perf_counter(), step
    t_end = None if spec.time_limit_s is None else t_last + spec.time_limit_s
    try:
        while step < spec.num_steps:
            batch = next(batches)
            state, metrics = step_fn(state, batch)
            step += 1
            out_of_time = t_end is not None and time.perf_counter() >= t_end
            last = step == spec.num_steps or out_of_time
            if step % 10 == 0 or last:
                metrics = jax.device_get(metrics)
                now = time.perf_counter()
                rate = (step - n_last) * spec.batch_size / max(now - t_last, 1e-9)
                t_last, n_last = now, step
                log.write(step, "train", dict(metrics, samples_per_s=rate))
                bar.set_postfix(dict(spec.postfix(metrics), **{"samples/s": f"{rate:.1f}"}))
            bar.update(1)
            if step % spec.eval_every == 0 or last:
                values, score = evaluate(state, step)
                log.write(step, "val", values)
                ckpts.save_best(step, state, spec.meta, score)
                bar.write(
                    f"[{spec.desc}] step {step}: "
                    + ", ".join(
                        f"{k}={_fmt(v)}" for k, v in values.items() if not isinstance(v, dict)
                    )
                )
            if step % spec.ckpt_every == 0 or last:
                ckpts.save(step, state, spec.meta)
            if stop.signum is not None:
                raise Interrupted(step, stop.signum)
            if out_of_time and step < spec.num_steps:
                bar.write(f"[{spec.desc}] time limit reached at step {step}: re-run to go on")
                break
    except KeyboardInterrupt as e:
        bar.write(f"[{spec.desc}] interrupted at step {step}: saving a checkpoint before exit")
        ckpts.save(step, state, spec.meta, force=True)
        if isinstance(e, Interrupted):
            raise
        raise Interrupted(step) from None
    finally:
        bar.close()
        restore_signals()
    return state


class _StopFlag:
    """SIGTERM (a `kill`, a scheduler's preemption) and Ctrl-C set `signum`; the loop checks it
    between steps. The handler never raises while a save or a host callback runs, except on a
    second Ctrl-C, which a user means as 'now'."""

    def __init__(self):
        self.signum: int | None = None

    def install(self) -> Callable[[], None]:
        if threading.current_thread() is not threading.main_thread():
            return lambda: None

        def handler(signum, frame):
            if self.signum is not None and signum == signal.SIGINT:
                raise KeyboardInterrupt
            self.signum = signum
            # os.write, not print: a handler that interrupts a print must not print.
            os.write(
                2, f"\n[signal {signum}] stopping after this step (Ctrl-C again: now)\n".encode()
            )

        old = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGINT)}
        return lambda: [signal.signal(s, h) for s, h in old.items()]


def _fmt(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)
