"""Benchmark: EMD (eq. 7) against scipy's exact LSA and ott-jax, then the chamfer rows.

EMD, batch 8 of shape-like pairs (sphere, torus and box surfaces; near pairs: the same surface
with noise 0.01; far pairs: scaled 0.9, shifted by 0.1 and noise 0.02) at n = 1024, 2048 and
16384: time and relative error against scipy's `linear_sum_assignment` (float64, timed in the
same process; at 16384 on pair 0 only, about 1.5-4 minutes). The metric's default
(`emd(x, y)`), the sparse and the dense Sinkhorn methods, the training loss
(`mode="train"`, n=1024, batch 32, forward+grad) and ott-jax's Sinkhorn (Euclidean cost) are
compared. Peak memory is that of a child process that runs only the case (VmHWM, the
ru_maxrss of its own image; ru_maxrss itself is in the JSON too).
The chamfer rows come from `benchmarks.bench_chamfer.run` when it is importable.

    python -m benchmarks.bench_losses [--quick] [--no-chamfer] [--out results/bench_losses.json]
    python -m benchmarks.bench_losses --certified-only [--kinds good blob wrong]

The certified rows time `emd(x, y, method="certified")` on completion pairs at 16384 points
(`benchmarks.emd_pairs`: a good completion, an under-trained blob, the wrong category, the
resampled partial, two samples of one surface) with each bracket, time, CPU time and peak
memory. The exact LSA value is read from the pair's cache (/tmp/emd_pairs, written by
`python -m benchmarks.emd_pairs --lsa 16384`) where present; else the certified bracket
itself is the reference (lower from a dual over all N^2 pairs, upper from a permutation).
--certified-only writes them alone to results/bench_losses_certified.json, with (at 16384) the
benchmark batch's certified row against its cached LSA value.

--quick skips the exact LSA at 16384, using results/bench_losses_exact16384.json (written by a
full run), and runs ott-jax on one pair only.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import pathlib
import resource
import time

import numpy as np

from benchmarks.child import run_in_child
from tests.helpers import SHAPES, surface_pair

BATCH = 8
RESULTS = pathlib.Path("results")
EXACT_CACHE = RESULTS / "bench_losses_exact16384.json"
CERTIFIED_KINDS = ("good", "blob", "wrong", "partial", "surface")


# ----------------------------------------------------------------------------- shapes


def bench_batch(n: int, batch: int = BATCH) -> tuple[np.ndarray, np.ndarray]:
    """The benchmark batch [batch, n, 3] x 2: shapes cycle sphere/torus/box, kinds alternate
    near/far, pair b has seed b."""
    pairs = [surface_pair(SHAPES[b % 3], n, ("near", "far")[b % 2], seed=b) for b in range(batch)]
    return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])


# ----------------------------------------------------------------------------- references


def exact_lsa(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Exact EMD of one pair by scipy's LSA in float64 -> (value, seconds, cdist included)."""
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial.distance import cdist

    t0 = time.perf_counter()
    cost = cdist(x.astype(np.float64), y.astype(np.float64))
    rows, cols = linear_sum_assignment(cost)
    value = float(cost[rows, cols].mean())
    return value, time.perf_counter() - t0


def ott_sinkhorn(x: np.ndarray, y: np.ndarray, eps_rel: float, max_iterations: int) -> dict:
    """ott-jax Sinkhorn (Euclidean cost, fixed epsilon eps_rel x diameter) on one pair: its
    reg_ot_cost, and our c-transform lower bound of its g, with the time of the solve."""
    import jax
    import jax.numpy as jnp
    from ott.geometry import costs, pointcloud
    from ott.problems.linear import linear_problem
    from ott.solvers.linear import sinkhorn

    from dpcgjax.losses.emd import c_transform_bound, diameter

    xj, yj = jnp.asarray(x), jnp.asarray(y)
    eps = float(eps_rel * diameter(xj, yj))
    solver = sinkhorn.Sinkhorn(max_iterations=max_iterations, threshold=1e-3)

    @jax.jit
    def solve(a, b):
        geom = pointcloud.PointCloud(a, b, cost_fn=costs.Euclidean(), epsilon=eps)
        out = solver(linear_problem.LinearProblem(geom))
        return out.reg_ot_cost, out.g, out.n_iters, out.converged

    jax.block_until_ready(solve(xj, yj))  # compile
    t0 = time.perf_counter()
    reg, g, iters, converged = jax.block_until_ready(solve(xj, yj))
    seconds = time.perf_counter() - t0
    n = x.shape[0]
    lower = float(
        jax.jit(c_transform_bound, static_argnums=3)(
            xj, yj, g, (n, n) if n <= 4096 else (256, 8192)
        )
    )
    return dict(
        reg_ot_cost=float(reg),
        lower=lower,
        seconds=seconds,
        iters=int(iters),
        converged=bool(converged),
    )


# ----------------------------------------------------------------------------- cases


def _emd_case(n: int, batch: int, options: dict, train: bool, queue) -> None:
    """Child process: times one EMD setting on the benchmark batch (second call; the first
    compiles) and puts values, bounds, times and the peak RSS on the queue."""
    import jax

    from dpcgjax.losses import emd

    x, y = bench_batch(n, batch)
    if train:
        vg = jax.jit(jax.value_and_grad(lambda a, b: emd(a, b, mode="train", **options).sum()))
        fn = lambda: jax.block_until_ready(vg(x, y))
        values = lambda: (
            np.asarray(jax.jit(lambda a, b: emd(a, b, mode="train", **options))(x, y)),
            None,
            None,
        )
    else:
        fn = lambda: jax.block_until_ready(emd(x, y, return_bounds=True, **options))
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = fn()
    seconds = time.perf_counter() - t0
    # the timed call's own outputs: a third solve cost a certified batch another minutes
    value, lower, upper = values() if train else tuple(np.asarray(v) for v in out)
    queue.put(
        dict(
            first_call_s=first,
            time_s=seconds,
            value=value.tolist(),
            lower=None if lower is None else lower.tolist(),
            upper=None if upper is None else upper.tolist(),
            peak_rss_mb=_peak_rss_mb(),
            ru_maxrss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        )
    )


def _peak_rss_mb() -> float:
    """This process's peak RSS (VmHWM), MB. Unlike ru_maxrss, which a spawned child inherits
    from its parent's size at fork time, VmHWM starts afresh at exec."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_emd_case(n: int, batch: int, options: dict, train: bool = False) -> dict:
    """Runs `_emd_case` in a fresh interpreter (its ru_maxrss is then its own)."""
    return run_in_child(
        _emd_case, (n, batch, options, train), timeout_s=3600, what=f"EMD case n={n} {options}"
    )


def _exact_values(n: int, batch: int, pairs: int, quick: bool) -> tuple[list[float], list[float]]:
    """Exact EMD and LSA time of the first `pairs` pairs of the benchmark batch."""
    if n == 16384 and quick and EXACT_CACHE.exists():
        cached = json.loads(EXACT_CACHE.read_text())
        return cached["exact"][:pairs], cached["lsa_s"][:pairs]
    if n > 4096:
        # In a child: the 2 GB cost matrix would otherwise raise the ru_maxrss that every
        # later child process inherits.
        with mp.get_context("spawn").Pool(1) as pool:
            out = pool.starmap(_exact_pair, [(n, batch, b) for b in range(pairs)])
    else:
        out = [_exact_pair(n, batch, b) for b in range(pairs)]
    if n == 16384:
        EXACT_CACHE.parent.mkdir(parents=True, exist_ok=True)
        EXACT_CACHE.write_text(
            json.dumps(
                {
                    "n": n,
                    "pairs": pairs,
                    "exact": [v for v, _ in out],
                    "lsa_s": [t for _, t in out],
                    "note": "scipy linear_sum_assignment, float64 cdist; pair b of bench_batch",
                },
                indent=1,
            )
        )
    return [v for v, _ in out], [t for _, t in out]


def _exact_pair(n: int, batch: int, b: int) -> tuple[float, float]:
    x, y = bench_batch(n, batch)
    return exact_lsa(x[b], y[b])


def _row(
    name: str, n: int, batch: int, res: dict, exact: list[float], lsa_s: list[float], note: str = ""
) -> dict:
    k = len(exact)
    rel = [v / e - 1.0 for v, e in zip(res["value"][:k], exact)]
    row = dict(
        loss="emd",
        setting=name,
        n=n,
        batch=batch,
        time_s=res["time_s"],
        per_pair_s=res["time_s"] / batch,
        first_call_s=res.get("first_call_s"),
        lsa_per_pair_s=float(np.mean(lsa_s)),
        speedup_vs_lsa=float(np.mean(lsa_s)) / (res["time_s"] / batch),
        exact_pairs=k,
        rel_err_mean=float(np.mean(rel)),
        rel_err_max_abs=float(np.max(np.abs(rel))),
        rel_err=rel,
        peak_rss_mb=res.get("peak_rss_mb"),
        note=note,
    )
    if res.get("lower") is not None:
        row["lower_rel"] = [lo / e - 1.0 for lo, e in zip(res["lower"][:k], exact)]
        row["upper_rel"] = [up / e - 1.0 for up, e in zip(res["upper"][:k], exact)]
    return row


CERTIFIED_16384 = (
    16384,
    "eval default (certified: auction + column generation)",
    {"method": "certified"},
)
# (n, setting, emd options) of the rows on the benchmark batch
EMD_PLAN = (
    (1024, "eval default (exact LSA callback)", {}),
    (1024, "sparse", {"method": "sparse"}),
    (2048, "eval default (exact LSA callback)", {}),
    (2048, "sparse", {"method": "sparse"}),
    (2048, "dense sinkhorn (lower bound)", {"method": "sinkhorn"}),
    (2048, "certified (auction + column generation)", {"method": "certified"}),
    (16384, "sparse", {"method": "sparse"}),
    CERTIFIED_16384,
)


def _batch_row(n: int, name: str, options: dict, quick: bool) -> dict:
    """One EMD setting on the benchmark batch against LSA (pair 0 alone at 16384)."""
    pairs = 1 if n == 16384 else BATCH
    res = run_emd_case(n, BATCH, options)
    exact, lsa_s = _exact_values(n, BATCH, pairs, quick)
    note = "exact on pair 0 only" if n == 16384 else ""
    return _row(name, n, BATCH, res, exact, lsa_s, note)


def run_emd(quick: bool = False) -> list[dict]:
    """Every EMD row (see the module docstring)."""
    from tqdm import tqdm

    rows = [
        _batch_row(n, name, options, quick)
        for n, name, options in tqdm(EMD_PLAN, desc="bench_losses emd", unit="case")
    ]
    # The training loss: n=1024, batch 32, forward+grad.
    res = run_emd_case(1024, 32, {}, train=True)
    exact, lsa_s = _exact_values(1024, 32, 32, quick)
    rows.append(
        _row(
            "train loss fwd+grad",
            1024,
            32,
            res,
            exact,
            lsa_s,
            "entropic dual; time is forward+grad",
        )
    )
    rows += run_certified(CERTIFIED_KINDS)
    rows += run_ott(quick)
    return rows


def _certified_case(kind: str, n: int, root: str, queue) -> None:
    """Child process: the certified solver on one completion pair, with wall and CPU time
    and the peak RSS. A one-round call first compiles the kernels (a second full solve
    would double the cost of a row); graph widths that only later rounds reach compile
    inside the timing."""
    import os

    from benchmarks.emd_pairs import build_pair, load_pair
    from dpcgjax.losses import emd

    path = pathlib.Path(root)
    if (path / f"{kind}.npz").exists():
        x, y, ref, ref_s = load_pair(path, kind, n)
    else:
        (x, y), ref, ref_s = build_pair(kind), None, None
        x, y = x[:n], y[:n]
    run = lambda **kw: [
        float(v[0]) for v in emd(x[None], y[None], method="certified", return_bounds=True, **kw)
    ]
    t0 = time.perf_counter()
    run(rounds=1)
    warmup = time.perf_counter() - t0
    c0, t0 = time.process_time(), time.perf_counter()
    value, lower, upper = run()
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    queue.put(
        dict(
            loss="emd",
            setting=f"certified on completion pair: {kind}",
            n=n,
            batch=1,
            value=value,
            lower=lower,
            upper=upper,
            gap=(upper - lower) / upper,
            lsa=ref,
            value_vs_lsa=None if ref is None else value / ref - 1.0,
            lsa_s=ref_s,  # scipy's LSA on the same pair, timed when the cache was written
            time_s=seconds,
            cpu_s=cpu,
            warmup_s=warmup,  # the one-round call that compiled the kernels
            peak_rss_mb=_peak_rss_mb(),
            loadavg=os.getloadavg()[0],
        )
    )


def run_certified(kinds, n: int = 16384, root: str = "/tmp/emd_pairs") -> list[dict]:
    """The certified rows (see the module docstring), one fresh child process per pair."""
    rows = []
    for kind in kinds:
        rows.append(
            run_in_child(_certified_case, (kind, n, root), timeout_s=7200, what=f"certified {kind}")
        )
        r = rows[-1]
        print(
            f"{n:>6} {kind:<8} lower {r['lower']:.6f} upper {r['upper']:.6f} gap "
            f"{100 * r['gap']:.2f}% LSA {r['lsa']} {r['time_s']:.1f} s (cpu {r['cpu_s']:.1f} s, "
            f"load {r['loadavg']:.1f}) peak {r['peak_rss_mb']:.0f} MB",
            flush=True,
        )
    return rows


def run_ott(quick: bool) -> list[dict]:
    """ott-jax Sinkhorn rows: fixed eps 3e-3 x diameter (where the eval `SinkhornOptions` schedule
    ends), at most 6000 iterations, on 2 pairs (1 with quick). 16384 is skipped (N^2 per iteration
    and thousands of iterations: far beyond a few minutes)."""
    rows = []
    pairs = 1 if quick else 2
    for n in (1024, 2048):
        x, y = bench_batch(n, BATCH)
        outs, exact, lsa_s = [], [], []
        for b in range(pairs):
            outs.append(ott_sinkhorn(x[b], y[b], 3e-3, 6000))
            e, t = exact_lsa(x[b], y[b])
            exact.append(e)
            lsa_s.append(t)
        per_pair = float(np.mean([o["seconds"] for o in outs]))
        rel = [o["reg_ot_cost"] / e - 1.0 for o, e in zip(outs, exact)]
        rows.append(
            dict(
                loss="emd",
                setting="ott-jax sinkhorn eps=3e-3 (reg_ot_cost)",
                n=n,
                batch=pairs,
                time_s=per_pair * pairs,
                per_pair_s=per_pair,
                lsa_per_pair_s=float(np.mean(lsa_s)),
                speedup_vs_lsa=float(np.mean(lsa_s)) / per_pair,
                exact_pairs=pairs,
                rel_err_mean=float(np.mean(rel)),
                rel_err_max_abs=float(np.max(np.abs(rel))),
                rel_err=rel,
                lower_rel=[o["lower"] / e - 1.0 for o, e in zip(outs, exact)],
                iters=[o["iters"] for o in outs],
                converged=[o["converged"] for o in outs],
                note="c-transform of its g in lower_rel",
            )
        )
    rows.append(
        dict(
            loss="emd",
            setting="ott-jax sinkhorn",
            n=16384,
            note="skipped: dense N^2 per iteration x thousands of iterations",
        )
    )
    return rows


def run_chamfer(quick: bool) -> list[dict]:
    """The chamfer engineer's rows, when `benchmarks.bench_chamfer` is importable."""
    try:
        from benchmarks import bench_chamfer
    except ImportError as err:
        return [dict(loss="chamfer", note=f"benchmarks.bench_chamfer not importable: {err}")]
    try:
        out = bench_chamfer.run(quick=quick)
    except Exception as err:  # their benchmark failing must not lose the EMD rows
        return [dict(loss="chamfer", note=f"benchmarks.bench_chamfer.run failed: {err!r}")]
    rows = out.get("rows", list(out.values())) if isinstance(out, dict) else list(out)
    return [dict(loss="chamfer", **r) for r in rows]


def format_table(rows: list[dict]) -> str:
    head = (
        f"{'n':>6} {'B':>3} {'setting':<42} {'s/pair':>8} {'LSA s/pair':>10} {'speedup':>8} "
        f"{'err mean':>9} {'|err| max':>9} {'peak MB':>8}"
    )
    lines = [head]
    for r in rows:
        if r.get("loss") != "emd" or "time_s" not in r:
            if r.get("loss") == "emd":
                lines.append(f"{r['n']:>6} {'':>3} {r['setting']:<42} {r.get('note', '')}")
            continue
        peak = f"{r['peak_rss_mb']:.0f}" if r.get("peak_rss_mb") else ""
        lines.append(
            f"{r['n']:>6} {r['batch']:>3} {r['setting']:<42} {r['per_pair_s']:>8.3f} "
            f"{r['lsa_per_pair_s']:>10.3f} "
            f"{r['speedup_vs_lsa']:>7.1f}x {100 * r['rel_err_mean']:>+8.2f}% "
            f"{100 * r['rel_err_max_abs']:>8.2f}% {peak:>8}"
        )
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick", action="store_true", help="reuse the cached 16384 exact value; ott on one pair"
    )
    parser.add_argument("--no-chamfer", action="store_true", help="skip the chamfer rows")
    parser.add_argument("--out", default=None, help="default results/bench_losses.json")
    parser.add_argument("--certified-only", action="store_true", help="only the certified rows")
    parser.add_argument("--kinds", nargs="*", default=list(CERTIFIED_KINDS))
    parser.add_argument("--n", type=int, default=16384, help="--certified-only: points per cloud")
    args = parser.parse_args(argv)
    if args.certified_only:
        out = pathlib.Path(args.out or RESULTS / "bench_losses_certified.json")
        rows = run_certified(args.kinds, args.n)
        if args.n == 16384 and EXACT_CACHE.exists():
            # and the benchmark batch's row, its pair 0 (a sphere) against the cached LSA value
            rows.append(_batch_row(*CERTIFIED_16384, quick=True))
            print(format_table(rows[-1:]))
        out.write_text(json.dumps(rows, indent=1))
        print(f"wrote {out}")
        return
    args.out = args.out or str(RESULTS / "bench_losses.json")
    rows = run_emd(args.quick)
    print(
        "EMD, batch 8 of sphere/torus/box pairs (near/far); error vs scipy LSA; speedup = LSA "
        "s/pair / s/pair"
    )
    print(format_table(rows))
    if not args.no_chamfer:
        chamfer_rows = run_chamfer(args.quick)
        rows += chamfer_rows
        try:
            from benchmarks import bench_chamfer

            print("\nchamfer")
            print(
                bench_chamfer.format_table(
                    [{k: v for k, v in r.items() if k != "loss"} for r in chamfer_rows]
                )
            )
        except Exception as err:  # the chamfer table is theirs; never lose the EMD results to it
            print(
                "chamfer rows: "
                f"{chamfer_rows if 'note' in chamfer_rows[0] else len(chamfer_rows)} ({err})"
            )
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
