"""Checkpoints of a run: two orbax managers (the last k steps and the best one), the
checkpoint's meta, and one-line reasons where a checkpoint does not fit."""

from __future__ import annotations

import dataclasses
import os
import pathlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import IO, Any

import jax
import orbax.checkpoint as ocp

from dpcgjax.train.lock import WorkdirLock

PyTree = Any


@dataclass
class Checkpoints:
    """Two orbax managers in one workdir: `checkpoints/` keeps the last k steps, `best/` the
    single best step by a validation metric (lower is better)."""

    workdir: pathlib.Path
    keep: int = 3
    # the workdir's lock while a run trains here: `open_run` sets it, `close` releases it
    lock: WorkdirLock | None = dataclasses.field(default=None, init=False, repr=False)
    _closed: bool = dataclasses.field(default=False, init=False, repr=False)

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
        """Closes both managers and releases the workdir lock that `open_run` took, if any.
        A second call does nothing."""
        if self._closed:
            return
        self._closed = True
        try:
            self.latest.wait_until_finished()
            self.best.wait_until_finished()
            self.latest.close()
            self.best.close()
        finally:
            lock, self.lock = self.lock, None
            if lock is not None:
                lock.release()


def saved_steps(workdir: str | pathlib.Path) -> list[int]:
    """The steps of the checkpoints saved in `workdir`, ascending (read from the folder
    names, without opening orbax)."""
    path = pathlib.Path(workdir) / "checkpoints"
    if not path.exists():
        return []
    return sorted(int(p.name) for p in path.iterdir() if p.name.isdigit())


def has_checkpoint(workdir: str | pathlib.Path) -> bool:
    return bool(saved_steps(workdir))


def read_meta(workdir: str | pathlib.Path) -> dict:
    """The `meta` dict saved with the latest checkpoint of `workdir` ({} when there is none)."""
    workdir = pathlib.Path(workdir).absolute()
    if not has_checkpoint(workdir):
        return {}
    with ocp.CheckpointManager(workdir / "checkpoints", item_names=("state", "meta")) as mngr:
        step = mngr.latest_step()
        out = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
    return dict(out["meta"] or {})


def restore_or_explain(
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


def write_atomic(path: str | pathlib.Path, write: Callable[[IO[bytes]], None]) -> None:
    """Calls `write(f)` on a temporary file, then renames it over `path`: a symbolic link
    planted at `path` (or at the temporary name) is replaced, never followed, and a crash never
    leaves half a file."""
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o644)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def write_text_atomic(path: str | pathlib.Path, text: str) -> None:
    """`write_atomic` of a text (UTF-8)."""
    write_atomic(path, lambda f: f.write(text.encode()))
