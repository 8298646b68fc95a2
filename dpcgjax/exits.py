"""Every command line's error-to-exit wrapper (`cli`), and the errors it knows.

Standard library only, so any layer (the data builder, the trainers, the API's command line)
can use it without importing what sits above it. (Importing it through the `dpcgjax` package
still imports jax: the package's `__init__` loads the API.)
"""

from __future__ import annotations

import pathlib
import signal
import sys
from collections.abc import Callable
from typing import Any


class WorkdirInUse(RuntimeError):
    """Another process holds the workdir's lock."""


class Interrupted(KeyboardInterrupt):
    """A run stopped by a signal or Ctrl-C after saving the checkpoint of `step`."""

    def __init__(self, step: int, signum: int = signal.SIGINT):
        super().__init__(f"interrupted at step {step} by signal {signum}")
        self.step, self.signum = step, signum


KNOWN_ERRORS = (ValueError, FileNotFoundError, WorkdirInUse)  # what a user can cause


def cli(
    body: Callable[[], Any],
    workdir: str | pathlib.Path | None = None,
    prog: str = "",
    *,
    errors: tuple[type[BaseException], ...] = KNOWN_ERRORS,
    on_interrupt: str = "",
) -> Any:
    """Runs a command line body: a known error (one of `errors`) prints one line,
    `<prog>: error: <message>`, and exits with status 2, never a traceback.

    An interrupt (Ctrl-C, or SIGTERM where a command turns it into one) is one line too, and
    exits with 128 + the signal's number: a trainer (`workdir` given) says what it saved; any
    other command says which step a training run it started saved, if one did, or
    `on_interrupt` (what is kept, how to go on).
    """
    lead = f"\n{prog}: " if prog else "\n"
    try:
        return body()
    except Interrupted as e:
        where = f"is saved in {workdir}" if workdir is not None else "of a training run is saved"
        print(
            f"{lead}interrupted: the checkpoint of step {e.step} {where}; "
            "re-run the same command to resume",
            file=sys.stderr,
        )
        raise SystemExit(128 + int(e.signum)) from None
    except KeyboardInterrupt as e:
        if workdir is not None:
            tail = " before training began; nothing was saved"
        else:
            tail = f"; {on_interrupt}" if on_interrupt else ""
        print(f"{lead}interrupted{tail}", file=sys.stderr)
        raise SystemExit(128 + int(getattr(e, "signum", signal.SIGINT))) from None
    except errors as e:
        print(f"{prog + ': ' if prog else ''}error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
