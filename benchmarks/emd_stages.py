"""Stage timings of the certified EMD solver on saved completion pairs (benchmarks.emd_pairs).

    python -m benchmarks.emd_stages N KIND... [option=value ...]

prints, per pair, the bracket, the LSA value cached in the pair file, wall and CPU time, the
load average and the peak RSS, then each stage's wall time and calls and the auction rounds
of each phase (the solver's functions wrapped with timers; one call per pair, compile
included). The pairs are read from /tmp/emd_pairs, or from the folder in $EMD_PAIRS (npz files
with x and y, e.g. the heavy tests' pairs saved from `tests.losses.test_emd_certified`).
"""

from __future__ import annotations

import collections
import os
import pathlib
import resource
import sys
import time

import jax
import numpy as np

from benchmarks.emd_pairs import load_pair
from dpcgjax.losses.emd import certified as C
from dpcgjax.losses.emd.options import CertifiedOptions, options_for

STAGES = (
    "coarse_guide",
    "guide_candidates",
    "matched_candidates",
    "auction",
    "complete_permutation",
    "best_columns",
)
STAGES += ("padded_graph", "add_edges", "slack", "chain_rows", "shortest_path_completion")


def timed(name, fn, log):
    def run(*args, **kw):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args, **kw))
        log[name].append(time.perf_counter() - t0)
        if name == "auction":
            log["auction_rounds"].append(int(out[2]))
        return out

    return run


def _value(default, text: str):
    """`text` as the type of an option's default; a bool takes 1/0, true/false, yes/no
    (bool("0") would be True)."""
    if isinstance(default, bool):
        if text.lower() not in ("1", "0", "true", "false", "yes", "no"):
            raise SystemExit(f"a boolean option takes 1 or 0, got {text!r}")
        return text.lower() in ("1", "true", "yes")
    try:
        return type(default)(text)
    except ValueError:
        raise SystemExit(f"an option of type {type(default).__name__} got {text!r}") from None


def parse_options(args: list[str]) -> CertifiedOptions:
    """The certified preset with the `name=value` items of `args` as overrides."""
    base = options_for("certified")
    over = dict(a.split("=", 1) for a in args if "=" in a)
    unknown = sorted(k for k in over if not hasattr(base, k))
    if unknown:
        raise SystemExit(f"unknown EMD option(s) {unknown}")
    over = {k: _value(getattr(base, k), v) for k, v in over.items()}
    return options_for("certified", **over)


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    n, kinds = int(argv[0]), [a for a in argv[1:] if "=" not in a]
    opts = parse_options(argv[1:])
    log = collections.defaultdict(list)
    for name in STAGES:
        setattr(C, name, timed(name, getattr(C, name), log))
    root = pathlib.Path(os.environ.get("EMD_PAIRS", "/tmp/emd_pairs"))
    for kind in kinds:
        x, y, ref, _ = load_pair(root, kind, n)
        c = np.concatenate([x, y]).astype(np.float64).mean(0)
        log.clear()
        c0, t0 = time.process_time(), time.perf_counter()
        trace = []
        out = C.certified_pair(x - c, y - c, opts, trace)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        gap = (out.upper - out.lower) / out.upper
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(
            f"{kind:8s} n={n} lower={out.lower:.6f} upper={out.upper:.6f} lsa={ref} "
            f"gap={100 * gap:.2f}% rounds={out.rounds} wall={wall:.1f}s cpu={cpu:.1f}s "
            f"load={os.getloadavg()[0]:.2f} maxrss={rss:.0f}MB",
            flush=True,
        )
        stages = {k: f"{sum(v):.2f}s/{len(v)}" for k, v in log.items() if k != "auction_rounds"}
        print("   ", stages, "auction rounds", log["auction_rounds"], flush=True)
        for t in trace:
            print("    round", {k: f"{v:.6g}" for k, v in t.items()}, flush=True)


if __name__ == "__main__":
    main()
