"""Benchmark: chamfer forward and forward+grad against scipy's cKDTree, batch 8.

For each size (2048 and 16384 points a cloud) and each backend of `dpcgjax.losses.chamfer`
("kdtree", "brute"), forward and forward+grad (value_and_grad w.r.t. both clouds, jitted)
are timed against the reference, a plain cKDTree (workers=-1) forward in both directions,
timed in the same process with its repetitions interleaved with the case's, since this
machine's speed drifts. Each case runs in its own child process, so its
peak RSS (ru_maxrss) is its own. A dense [8, 16384, 16384] float32 matrix would be 8.6 GB.

    python -m benchmarks.bench_chamfer [--quick] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import time

from tqdm import tqdm

from benchmarks.child import run_in_child

BATCH = 8
BACKENDS = ("kdtree", "brute")
MODES = ("forward", "forward+grad")


def _rss_mb() -> float:
    """Current resident set size of this process, MB."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def _clouds(n: int, seed: int = 0):
    """Two [BATCH, n, 3] float32 clouds on the unit sphere, the second with noise 0.01."""
    import numpy as np

    rng = np.random.default_rng(seed)

    def sphere():
        p = rng.normal(size=(BATCH, n, 3))
        return p / np.linalg.norm(p, axis=-1, keepdims=True)

    return sphere().astype(np.float32), (sphere() + 0.01 * rng.normal(size=(BATCH, n, 3))).astype(
        np.float32
    )


def _ckdtree_forward(x, y) -> None:
    from scipy.spatial import cKDTree

    for a, b in zip(x, y):
        cKDTree(b).query(a, k=1, workers=-1)
        cKDTree(a).query(b, k=1, workers=-1)


def _case_fn(backend: str, mode: str, x, y):
    """A no-argument callable running one case to completion."""
    import jax

    from dpcgjax.losses import chamfer

    xj, yj = jax.device_put(x), jax.device_put(y)
    if backend == "ckdtree":
        return lambda: _ckdtree_forward(x, y)
    if mode == "forward":
        return lambda: chamfer(xj, yj, "paper", backend=backend).block_until_ready()
    vg = jax.jit(
        jax.value_and_grad(
            lambda a, b: chamfer(a, b, "paper", backend=backend).sum(), argnums=(0, 1)
        )
    )
    return lambda: jax.block_until_ready(vg(xj, yj))


def _child(n: int, backend: str, mode: str, reps: int, queue) -> None:
    """Times one case and the cKDTree reference, interleaved; puts a result dict on queue."""
    x, y = _clouds(n)
    fn = _case_fn(backend, mode, x, y)
    base = _rss_mb()
    t0 = time.perf_counter()
    fn()  # compile and warm up
    first = time.perf_counter() - t0
    _ckdtree_forward(x, y)
    times, ref_times = [], []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        _ckdtree_forward(x, y)
        ref_times.append(time.perf_counter() - t0)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KB on Linux
    t, ref = statistics.median(times), statistics.median(ref_times)
    queue.put(
        dict(
            n=n,
            batch=BATCH,
            backend=backend,
            mode=mode,
            reps=reps,
            time_s=t,
            time_min_s=min(times),
            first_call_s=first,
            ckdtree_s=ref,
            ratio_to_ckdtree=t / ref,
            base_rss_mb=base,
            peak_rss_mb=peak,
            peak_over_base_mb=peak - base,
        )
    )


def _run_case(n: int, backend: str, mode: str, reps: int) -> dict:
    return run_in_child(
        _child,
        (n, backend, mode, reps),
        timeout_s=1800,
        what=f"benchmark case n={n} {backend} {mode}",
    )


def run(quick: bool = False) -> list[dict]:
    """Runs every case; returns one dict a case (times in s, memory in MB).

    Args:
      quick: 2048 points only with 2 repetitions (a smoke run), instead of 2048 and 16384.

    Returns:
      Dicts with n, batch, backend ("ckdtree" is the reference itself), mode, time_s (median),
      time_min_s, first_call_s (compile included), ckdtree_s (reference median, same
      process), ratio_to_ckdtree, base_rss_mb, peak_rss_mb, peak_over_base_mb.
    """
    sizes = (2048,) if quick else (2048, 16384)
    cases = [(n, "ckdtree", "forward") for n in sizes]
    cases += [(n, b, m) for n in sizes for b in BACKENDS for m in MODES]
    results = []
    for n, backend, mode in tqdm(cases, desc="bench_chamfer", unit="case"):
        reps = 2 if quick else (3 if backend == "brute" and n > 4096 else 7)
        results.append(_run_case(n, backend, mode, reps))
    return results


def format_table(results: list[dict]) -> str:
    head = (
        f"{'n':>6} {'backend':>8} {'mode':>13} {'time s':>8} {'cKDTree s':>9} {'ratio':>6} "
        f"{'peak MB':>8} {'+base MB':>8}"
    )
    rows = [head]
    for r in results:
        rows.append(
            f"{r['n']:>6} {r['backend']:>8} {r['mode']:>13} {r['time_s']:>8.3f} "
            f"{r['ckdtree_s']:>9.3f} "
            f"{r['ratio_to_ckdtree']:>6.2f} {r['peak_rss_mb']:>8.0f} {r['peak_over_base_mb']:>8.0f}"
        )
    return "\n".join(rows)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2048 points only, 2 repetitions")
    parser.add_argument("--json", help="also write the results to this JSON file")
    args = parser.parse_args(argv)
    results = run(quick=args.quick)
    print(
        f"chamfer, batch {BATCH}, unit-sphere clouds; ratio = time / cKDTree forward (same process)"
    )
    print(format_table(results))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
