"""The certified EMD's bracket, rounds and time on the heavy tests' 16384-point pairs.

    PYTHONPATH=. python -m benchmarks.emd_test_pairs [KIND ...] [option=value ...]

With no KIND, every kind once; `option=value` overrides a `CertifiedOptions` field (e.g. k_grow=64).

Kinds are those of `tests.losses.test_emd_certified.completion_pair` (good, blob, wrong,
partial, surface), solved in the order given in one process, so a kind named twice shows its
time once compiled. Run it alone on the cores: the wall times are only fair there.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from benchmarks.emd_stages import parse_options
from dpcgjax.losses.emd import certified
from dpcgjax.losses.emd.options import CertifiedOptions
from tests.losses.test_emd_certified import KINDS, completion_pair


def solve(kind: str, n: int, opts: CertifiedOptions) -> dict:
    x, y = completion_pair(kind, n)
    c = np.concatenate([x, y]).mean(0)
    t0, p0 = time.perf_counter(), time.process_time()
    out = certified.certified_pair(x - c, y - c, opts)
    wall, cpu = time.perf_counter() - t0, time.process_time() - p0
    bracket = (out.upper - out.lower) / out.upper
    return dict(
        kind=kind,
        lower=out.lower,
        upper=out.upper,
        bracket=bracket,
        rounds=out.rounds,
        wall=wall,
        cpu=cpu,
    )


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("items", nargs="*", help=f"kinds ({', '.join(KINDS)}) and option=value")
    p.add_argument("--n", type=int, default=16384)
    p.add_argument("--gap", type=float, default=0.01, help="the bracket to stop at")
    args = p.parse_args(argv)
    kinds = [a for a in args.items if "=" not in a] or list(KINDS)
    bad = sorted(set(kinds) - set(KINDS))
    if bad:
        p.error(f"unknown kind(s) {bad}; kinds are {list(KINDS)}")
    opts = parse_options([f"gap={args.gap}"] + [a for a in args.items if "=" in a])
    print(f"load average at the start: {os.getloadavg()[0]:.2f}")
    for kind in kinds:
        r = solve(kind, args.n, opts)
        print(
            f"{kind}: lower {r['lower']:.6f} upper {r['upper']:.6f} bracket "
            f"{100 * r['bracket']:.2f} % rounds {r['rounds']} wall {r['wall']:.1f} s "
            f"cpu {r['cpu']:.1f} s (load {os.getloadavg()[0]:.2f})",
            flush=True,
        )


if __name__ == "__main__":
    main()
