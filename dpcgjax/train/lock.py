"""The workdir lock: one training process per workdir, held by an exclusive `flock`."""

from __future__ import annotations

import fcntl
import os
import pathlib
from typing import Any

import jax

from dpcgjax.exits import WorkdirInUse

PyTree = Any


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
