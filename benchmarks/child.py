"""Running one benchmark case in a fresh interpreter, so that its JAX state and its peak memory
are its own."""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable


def run_in_child(target: Callable, args: tuple, *, timeout_s: float, what: str) -> dict:
    """Calls `target(*args, queue)` in a spawned process and returns what it puts on `queue`.

    Raises:
      RuntimeError: the process exited with an error (`what` names the case).
    """
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=target, args=(*args, queue))
    proc.start()
    try:
        result = queue.get(timeout=timeout_s)
    finally:
        proc.join()
    if proc.exitcode != 0:
        raise RuntimeError(f"{what} exited with code {proc.exitcode}")
    return result
