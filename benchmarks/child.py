"""Running one benchmark case in a fresh interpreter, so that its JAX state and its peak memory
are its own."""

from __future__ import annotations

import multiprocessing as mp
import queue as queue_lib
import time
from collections.abc import Callable

POLL_S = 0.5  # how often a wait checks that the child is still alive


def run_in_child(target: Callable, args: tuple, *, timeout_s: float, what: str) -> dict:
    """Calls `target(*args, queue)` in a spawned process and returns what it puts on `queue`.

    Raises:
      RuntimeError: the process exited with an error or without a result, or ran past
        `timeout_s` (then it is terminated); `what` names the case.
    """
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=target, args=(*args, queue))
    proc.start()
    deadline = time.monotonic() + timeout_s
    try:
        result = _wait_for_result(queue, proc, deadline)
        proc.join(timeout=max(deadline - time.monotonic(), POLL_S))
    except BaseException:  # Ctrl-C: leave no child behind
        proc.terminate()
        raise
    if proc.is_alive():
        proc.terminate()
        proc.join()
        raise RuntimeError(f"{what} ran past its {timeout_s:g} s and was stopped")
    if proc.exitcode != 0:
        raise RuntimeError(f"{what} exited with code {proc.exitcode}")
    if result is None:
        raise RuntimeError(f"{what} exited without a result")
    return result


def _wait_for_result(queue, proc, deadline: float) -> dict | None:
    """The child's result; None when it died without one or the deadline passed (a crashed
    child is noticed within POLL_S, not at the deadline)."""
    while time.monotonic() < deadline:
        try:
            return queue.get(timeout=POLL_S)
        except queue_lib.Empty:
            if not proc.is_alive():
                try:  # its last put may land just after it exits
                    return queue.get(timeout=POLL_S)
                except queue_lib.Empty:
                    return None
    return None
