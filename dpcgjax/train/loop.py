"""Machinery shared by the training pipelines: checkpoints, metrics log, progress, curves.

Each pipeline (`ed.py`, `gan.py`, `classifier.py`) owns its model, loss and update step;
everything about running a step loop safely lives here once: opening a run (lock the workdir,
check the saved config, restore, only then write `config.json`), loading a finished run,
orbax checkpoints (keep the last k and the best by a validation metric), signals that stop
between steps, JSONL metrics, a tqdm bar, `curves.png`, and `cli`, the one-line errors of every
command line.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
import logging
import os
import pathlib
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import jax
import numpy as np
import optax
import orbax.checkpoint as ocp
from tqdm.auto import tqdm

# The command-line wrapper and its errors (standard library only); importable from here too.
from dpcgjax.exits import KNOWN_ERRORS as KNOWN_ERRORS
from dpcgjax.exits import Interrupted, WorkdirInUse
from dpcgjax.exits import cli as cli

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
    # the workdir's lock while a run trains here: `open_run` sets it, `close` releases it
    lock: WorkdirLock | None = dataclasses.field(default=None, init=False, repr=False)

    def __post_init__(self):
        self.workdir = pathlib.Path(self.workdir).absolute()
        self.workdir.mkdir(parents=True, exist_ok=True)
        # Synchronous saves: a run interrupted right after `save` must find the files there.
        self.latest = ocp.CheckpointManager(
            self.workdir / "checkpoints",
            options=ocp.CheckpointManagerOptions(
                max_to_keep=self.keep, enable_async_checkpointing=False
            ),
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
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)
            ),
            force=force,
        )

    def save_best(self, step: int, state: PyTree, meta: dict, score: float) -> None:
        if step in self.best.all_steps():
            return
        self.best.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)
            ),
            metrics={"score": float(score)},
            force=True,
        )

    def latest_step(self) -> int | None:
        return self.latest.latest_step()

    def restore(
        self, target: PyTree, *, which: str = "latest", step: int | None = None
    ) -> tuple[PyTree, dict]:
        """Restores into the structure of `target` (a state or its abstract shape tree)."""
        mngr = self.latest if which == "latest" else self.best
        if step is None:
            step = mngr.latest_step() if which == "latest" else mngr.best_step()
        if step is None:
            raise FileNotFoundError(f"no {which} checkpoint in {self.workdir}")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target)
        out = mngr.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
            ),
        )
        return out["state"], dict(out["meta"])

    def close(self) -> None:
        """Closes both managers and releases the workdir lock that `open_run` took, if any."""
        try:
            self.latest.wait_until_finished()
            self.best.wait_until_finished()
            self.latest.close()
            self.best.close()
        finally:
            lock, self.lock = self.lock, None
            if lock is not None:
                lock.release()


def has_checkpoint(workdir: str | pathlib.Path) -> bool:
    path = pathlib.Path(workdir) / "checkpoints"
    return path.exists() and any(p.name.isdigit() for p in path.iterdir())


def read_meta(workdir: str | pathlib.Path) -> dict:
    """The `meta` dict saved with the latest checkpoint of `workdir` ({} when there is none)."""
    workdir = pathlib.Path(workdir).absolute()
    if not has_checkpoint(workdir):
        return {}
    with ocp.CheckpointManager(workdir / "checkpoints", item_names=("state", "meta")) as mngr:
        step = mngr.latest_step()
        out = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
    return dict(out["meta"] or {})


def _restore_or_explain(
    ckpts: Checkpoints, state: PyTree, which: str = "latest", what: str = ""
) -> PyTree:
    """Restores, or says in one line why the checkpoint does not fit: a run of another kind
    (an ED run where a GAN run was expected) is named as what it is, never offered for deletion.
    `what` (e.g. "an encoder-decoder run") marks a run being read, not trained into."""
    try:
        restored, _ = ckpts.restore(state, which=which)
    except FileNotFoundError:
        raise
    except Exception as e:  # orbax raises several types for a tree of other shapes
        try:
            kind = read_meta(ckpts.workdir).get("kind")
        except Exception:
            kind = None
        held = RUN_KINDS.get(kind, f"a {kind}") + " run" if kind else None
        if what and held and held != what:
            raise ValueError(f"{ckpts.workdir} holds {held}, not {what}; name {what}") from None
        if held:
            raise ValueError(
                f"{ckpts.workdir} holds {held} whose checkpoint does not fit this config "
                f"({type(e).__name__}); pick another workdir"
            ) from None
        raise ValueError(
            f"{ckpts.workdir}: its checkpoint does not fit this config ({type(e).__name__}); "
            "pick another workdir or delete this one"
        ) from None
    return restored


# A checkpoint's meta "kind", as the loaders' `what` names it.
RUN_KINDS = {"ed": "an encoder-decoder", "gan": "a GAN", "classifier": "a classifier"}


def write_text_atomic(path: str | pathlib.Path, text: str) -> None:
    """Writes `path` through a temporary file renamed over it: a symbolic link planted at
    `path` is replaced, never followed, and a crash never leaves half a file."""
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o644)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------
# Opening and loading a run: one lock, one config check, then restore, then write.


_HELD: dict[pathlib.Path, WorkdirLock] = {}  # the locks this process holds, by path


class WorkdirLock:
    """An exclusive `flock` on `<workdir>/.lock` while a process trains there.

    The kernel drops the lock when its process ends, however it ends, so a crash never leaves
    a stale lock behind; the second process of one workdir fails at once with one line. Within
    one process a new lock takes over the old one (a notebook retrying a failed run).
    """

    def __init__(self, workdir: str | pathlib.Path):
        # The processes of one multi-host job share a workdir: each takes its own lock file, so
        # they never block each other, while a second job's process i still meets the first's.
        pi = jax.process_index()
        self.path = (pathlib.Path(workdir) / (".lock" if pi == 0 else f".lock-p{pi}")).absolute()
        stale = _HELD.pop(self.path, None)
        if stale is not None:  # this process left it behind (a run that failed before closing)
            stale.release()
        try:  # O_NOFOLLOW: a link planted at .lock must not truncate the file it points to
            self._fd: int | None = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as e:
            raise ValueError(
                f"{self.path} is not a plain lock file ({e.strerror}); a symbolic link there is "
                "never followed: remove it"
            ) from None
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(self._fd, 64).decode(errors="replace").strip() or "another process"
            os.close(self._fd)
            self._fd = None
            raise WorkdirInUse(
                f"{workdir} is in use by {holder} (one training per workdir); wait for it to end "
                "or pick another workdir"
            ) from None
        os.ftruncate(self._fd, 0)
        os.write(self._fd, f"pid {os.getpid()}".encode())
        _HELD[self.path] = self

    def release(self) -> None:
        if _HELD.get(self.path) is self:
            del _HELD[self.path]
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def lock_early(workdir: str | pathlib.Path) -> WorkdirLock:
    """A command line's first act: the workdir's lock, taken before the seconds of building a
    model, so that a busy workdir is reported at once. `open_run` in this process takes it over."""
    pathlib.Path(workdir).mkdir(parents=True, exist_ok=True)
    return WorkdirLock(workdir)


def config_json(cfg: Any) -> str:
    """The `config.json` text of a frozen config dataclass."""
    return json.dumps(dataclasses.asdict(cfg), indent=2, sort_keys=True)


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
    saved = dataclasses.asdict(read_config(read_json(path)))
    changes = changed_settings(saved, dataclasses.asdict(cfg), extends)
    for name, content in (sidecars or {}).items():
        side = workdir / name
        if side.exists():
            held = read_json(side)
            # a key the run does not record yet (written before it was recorded) is not compared
            changes += changed_settings(held, {k: v for k, v in content.items() if k in held})
    wanted = dataclasses.asdict(cfg)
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
                state = _restore_or_explain(ckpts, state)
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
    try:
        cfg = read_config(json.loads(path.read_text()))
    except (json.JSONDecodeError, TypeError, ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a readable config ({type(e).__name__}: {e})") from None
    ckpts = Checkpoints(workdir, keep=cfg.keep)
    try:
        try:
            state = _restore_or_explain(ckpts, make_state(cfg), which, what)
        except FileNotFoundError:
            state = _restore_or_explain(ckpts, make_state(cfg), "latest", what)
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


def positive_int(text: str) -> int:
    """argparse type of a count (steps, epochs, sizes): an integer >= 1, else one line."""
    import argparse

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def steps_per_epoch(n_items: int, per_step: int) -> int:
    """Steps that show each of n_items once, per_step a step (at least 1: fewer items wrap)."""
    if per_step < 1:
        raise ValueError(f"items per step must be positive, got {per_step}")
    return max(1, n_items // per_step)


# ---------------------------------------------------------------------------------------------
# Metrics log.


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
    # A sitting's wall budget (seconds of the loop): once spent, the step is evaluated and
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
    """Runs steps `start_step .. spec.num_steps`, evaluating, logging and checkpointing.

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
        ckpts.close()
        if isinstance(e, Interrupted):
            raise
        raise Interrupted(step) from None
    except BaseException:
        ckpts.close()  # releases the workdir lock
        raise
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
