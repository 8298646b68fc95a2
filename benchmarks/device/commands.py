"""Commands run in process groups of their own, so that a timeout or a stopped worker ends all
of a command's processes."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess


def run_cmd(cmd: list[str], timeout: float, **kw) -> tuple[int, str]:
    """(exit status, output) of a command in a process group of its own, all of which is
    killed past `timeout` (then 124); 127 when the command is missing."""
    try:
        proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            start_new_session=True, **kw,
        )  # fmt: skip
    except FileNotFoundError:
        return 127, f"{cmd[0]}: not found"
    CHILDREN.add(proc.pid)
    try:
        out, _ = proc.communicate(timeout=max(timeout, 1))
    except subprocess.TimeoutExpired:
        end_group(proc.pid)
        out, _ = proc.communicate()
        return 124, f"{' '.join(cmd[:4])}: timed out after {timeout:.0f} s\n{out[-300:]}"
    finally:
        CHILDREN.discard(proc.pid)
    return proc.returncode, out.strip()


CHILDREN: set[int] = set()  # the process groups of the commands running now


def end_group(pid: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, signal.SIGKILL)


def end_children_and_exit(signum, frame) -> None:
    """A worker told to stop (SIGTERM) ends its commands' process groups first."""
    for pid in list(CHILDREN):
        end_group(pid)
    os._exit(128 + signum)
