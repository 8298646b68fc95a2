"""`python -m dpcgjax.data build|gallery ...`: build the synthetic benchmark, draw its gallery."""

from __future__ import annotations

import argparse
import sys
import time

from dpcgjax.data.build import DEFAULT_PER_CATEGORY, build, default_root
from dpcgjax.data.synthetic import CATEGORIES, VARIETIES
from dpcgjax.exits import cli


def _categories(text: str) -> tuple[str, ...]:
    names = tuple(c.strip() for c in text.split(",") if c.strip())
    unknown = [c for c in names if c not in CATEGORIES]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"unknown categories {unknown or text!r}; choose from {','.join(CATEGORIES)}"
        )
    return names


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dpcgjax.data", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="write the synthetic benchmark in PCN's layout (resumable)")
    b.add_argument(
        "--out", default=None, help=f"output folder (default: $DPCGJAX_DATA or {default_root()})"
    )
    b.add_argument(
        "--per-category",
        type=int,
        default=DEFAULT_PER_CATEGORY,
        help="models per category; val = test = max(1, round(0.1 N)), train the rest",
    )
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    b.add_argument(
        "--categories",
        type=_categories,
        default=CATEGORIES,
        help="comma-separated subset, e.g. chair,table (default: all 8)",
    )
    b.add_argument("--quiet", action="store_true", help="no progress bars")
    b.add_argument(
        "--variety",
        choices=VARIETIES,
        default="base",
        help="generator set: base (the embedded benchmark) or wide (more sub-types "
        f"and LiDAR partials; default folder {default_root('wide')})",
    )
    g = sub.add_parser("gallery", help="draw models of each category, a depth (and LiDAR) partial")
    g.add_argument("--out", default="results/dataset_gallery.png")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--variety", choices=VARIETIES, default="wide")
    g.add_argument("--models", type=int, default=6, help="models per category (distinct sub-types)")
    g.add_argument("--partials", type=int, default=1, help="depth views of each category's model 0")
    return p


def _run(args: argparse.Namespace) -> None:
    if args.cmd == "build":
        start = time.perf_counter()
        root = build(
            args.out,
            args.per_category,
            args.seed,
            args.workers,
            args.categories,
            not args.quiet,
            args.variety,
        )
        print(f"built {root} in {time.perf_counter() - start:.1f} s")
    else:
        from dpcgjax.data.gallery import dataset_gallery

        out = dataset_gallery(args.out, args.seed, args.partials, None, args.variety, args.models)
        print(f"wrote {out}")


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)

    # SIGTERM or Ctrl-C (the build raises either as a KeyboardInterrupt carrying its signal):
    # one line, the workers stopped silently
    cli(
        lambda: _run(args),
        prog="python -m dpcgjax.data",
        errors=(ValueError, OSError),
        on_interrupt="the finished models are kept: re-run the same command to resume",
    )


if __name__ == "__main__":
    main()
