"""The command-line flags of the trainers: the shared ones, and one override parser.

An override is a flag that sets one config field. A flag given is a value, 0 included: it is
never dropped for being falsy. A count below its least valid value, or a value the config
itself refuses, ends the command with one line naming the flag.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from dpcgjax.config import MATMUL_DTYPES


def count(minimum: int = 1) -> Callable[[str], int]:
    """argparse type of a count (steps, epochs, sizes): a whole number >= `minimum`."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {value}")
        return value

    return parse


def positive(text: str) -> float:
    """argparse type of a rate or a duration: a number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value:g}")
    return value


def boolean(text: str) -> bool:
    """argparse type of a switch that a preset may set either way: yes/no (true/false, 1/0)."""
    value = text.strip().lower()
    if value in ("yes", "true", "1"):
        return True
    if value in ("no", "false", "0"):
        return False
    raise argparse.ArgumentTypeError(f"expected yes or no, got {text!r}")


@dataclass(frozen=True)
class Override:
    """A flag that sets one config field: `--steps N` -> `num_steps`."""

    flag: str  # "--steps"
    field: str  # the config field it sets
    type: Callable[[str], Any] = str  # count(1), count(0), positive, str, ...
    help: str = ""
    metavar: str | None = None
    choices: Sequence[str] | None = None

    @property
    def dest(self) -> str:
        return self.flag.lstrip("-").replace("-", "_")


def add_overrides(parser: argparse.ArgumentParser, overrides: Sequence[Override]) -> None:
    """Adds one flag per override (default None: the preset's value)."""
    for o in overrides:
        parser.add_argument(
            o.flag,
            dest=o.dest,
            type=o.type,
            default=None,
            help=o.help,
            metavar=o.metavar,
            choices=o.choices,
        )


def apply_overrides(
    cfg: Any,
    args: argparse.Namespace,
    overrides: Sequence[Override],
    parser: argparse.ArgumentParser | None = None,
    **extra: Any,
) -> Any:
    """`cfg` with every override given on the command line (a flag not given is None; any
    other value, 0 and "" included, is set), and the `extra` fields. A value the config refuses
    (its `__post_init__` raises ValueError) exits through `parser.error`: one line."""
    changes = {o.field: v for o in overrides if (v := getattr(args, o.dest)) is not None}
    try:
        return dataclasses.replace(cfg, **changes, **extra)
    except ValueError as e:
        if parser is None:
            raise
        parser.error(str(e))


def add_run_flags(parser: argparse.ArgumentParser, workdir_default: str) -> None:
    """The flags every trainer has: --workdir, --max-minutes and --distributed."""
    parser.add_argument("--workdir", default=None, help=f"default: {workdir_default}")
    parser.add_argument(
        "--max-minutes",
        type=positive,
        default=None,
        metavar="M",
        help="end the run after M minutes of training (evaluated and saved); re-running "
        "the same command goes on",
    )
    parser.add_argument(
        "--distributed",
        action="store_true",
        help="multi-host: call jax.distributed.initialize() first",
    )


def add_matmul_dtype(parser: argparse.ArgumentParser, note: str = "") -> None:
    """--matmul-dtype: the encoder-decoders' matmul input precision (None: the preset's)."""
    parser.add_argument(
        "--matmul-dtype",
        default=None,
        choices=MATMUL_DTYPES,
        help="the matmuls' input precision (accumulation, parameters and losses stay float32; "
        "default: the preset's); bfloat16 pays only on hardware that has it (AVX-512 BF16 or "
        "AMX CPUs, GPUs)" + note,
    )


def time_limit_s(args: argparse.Namespace) -> float | None:
    """The seconds of --max-minutes (None: no limit)."""
    return None if args.max_minutes is None else 60 * args.max_minutes
