"""The certified EMD's bracket, rounds and time on the tables' own 16384-point completions.

    PYTHONPATH=. python -m benchmarks.emd_table_pairs [ITEM ...] [OPTION=VALUE ...] [--model ned]

N-DPC's (or DPCG-Net's) completions of test items (default 0 14 30: an airplane, a cabinet, a
chair) from the depth views, exactly as Table I and `experiments.full_resolution` make them,
each against its truth, solved twice in one process after a warm-up solve of the first: the
first solve of a pair compiles the graph shapes it meets first, the second is warm. Run it
alone on the cores: the wall times are only fair there.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def table_pairs(items: list[int], model: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """(completion, truth) [16384, 3] float32 of each test item, centred together."""
    from dpcgjax.evaluation import EvalConfig, complete_items
    from experiments import registry

    runs = registry.Runs()
    partials, completes, _ = registry.test_items(runs.data_root(), 8)
    predict, n_input = registry.predictor(runs, model, train_missing=False)
    dense, _ = complete_items(predict, partials, EvalConfig(n_input=n_input, eval_points=1024))
    out = []
    for i in items:
        x, y = dense[i], np.asarray(completes[i], np.float32)
        c = np.concatenate([x, y]).astype(np.float64).mean(0)
        out.append(((x - c).astype(np.float32), (y - c).astype(np.float32)))
    return out


def main(argv=None) -> None:
    from benchmarks.emd_stages import parse_options
    from dpcgjax.losses.emd import certified

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("items", nargs="*", help="test items (default 0 14 30) and option=value")
    p.add_argument("--model", default="ned", choices=("ned", "dpcg"))
    args = p.parse_args(argv)
    opts = parse_options(args.items)  # the eval preset with the option=value items
    args.items = [int(a) for a in args.items if "=" not in a] or [0, 14, 30]
    pairs = table_pairs(args.items, args.model)
    certified.certified_pair(*pairs[0], opts)  # compiles the first pair's shapes
    for i, (x, y) in zip(args.items, pairs):
        # The first solve compiles the shapes this pair meets first; the second is warm.
        times = []
        for _ in range(2):
            t0, c0 = time.perf_counter(), time.process_time()
            b = certified.certified_pair(x, y, opts)
            times.append((time.perf_counter() - t0, time.process_time() - c0))
        (wall1, cpu1), (wall, cpu) = times
        print(
            f"item {i}: lower {b.lower:.6f} upper {b.upper:.6f} bracket "
            f"{100 * (b.upper - b.lower) / b.upper:.3f} % rounds {b.rounds} "
            f"wall {wall:.1f} s cpu {cpu:.1f} s (first solve {wall1:.1f} s, cpu {cpu1:.1f} s)",
            flush=True,
        )


if __name__ == "__main__":
    main()
