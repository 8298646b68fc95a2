"""The training EMD's readouts against the exact matching, on the shipped model's coarse clouds.

    python -m benchmarks.train_emd_gradient [--weights cpu-long] [--n 32] [--split val]

For each readout of `emd(mode="train")` ("entropic", "debiased") on the coarse output [1024, 3]
of `--n` shapes against random 1024-point subsets of their truth, prints the value over the
exact EMD (scipy LSA), the cosine of its gradient with the exact matching's (d/dx of mean
||x_i - y_sigma(i)||), and the jitted value-and-gradient time of the batch (median of 3, after
one compile). Writes results/train_emd_gradient.json.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

READOUTS = ("entropic", "debiased")


def exact_matching(x: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray]:
    """(EMD, its gradient w.r.t. x) of one pair x, y [N, 3]: (x_i - y_s(i)) / |...| / N."""
    cost = cdist(x.astype(np.float64), y.astype(np.float64))
    r, c = linear_sum_assignment(cost)
    d = x[r] - y[c]
    norm = np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return float(cost[r, c].mean()), d / norm / len(x)


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sum(a * b) / (np.linalg.norm(a) * np.linalg.norm(b)))


def coarse_clouds(weights: str, n: int, split: str, seed: int = 0):
    """(coarse outputs [n, M, 3], truth subsets [n, M, 3]) of the first view of n shapes."""
    from dpcgjax.api import load_weights, resolve_checkpoint
    from dpcgjax.data.build import ensure_dataset
    from dpcgjax.data.pcn import load_packed
    from dpcgjax.models.autoencoder import AutoEncoder
    from dpcgjax.points import resample
    from dpcgjax.train.ed import validation_items

    params, cfg, _, _ = load_weights(resolve_checkpoint(weights))
    partials, completes, _ = validation_items(load_packed(ensure_dataset(None), split), n)
    rng = np.random.default_rng(seed)
    batch = np.stack([resample(p, cfg.data.n_input, rng) for p in partials]).astype(np.float32)
    coarse = np.asarray(AutoEncoder(cfg.model).apply({"params": params}, batch)["coarse"])
    m = coarse.shape[1]
    truth = np.stack([c[rng.choice(len(c), m, replace=False)] for c in completes])
    return coarse, truth.astype(np.float32)


def measure(coarse: np.ndarray, truth: np.ndarray, readout: str) -> dict:
    from dpcgjax.losses import emd

    def loss(a, b):
        per_pair = emd(a, b, mode="train", readout=readout)
        return per_pair.sum(), per_pair

    fn = jax.jit(jax.value_and_grad(loss, has_aux=True))
    x, y = jnp.asarray(coarse), jnp.asarray(truth)
    jax.block_until_ready(fn(x, y))
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        (_, values), grads = jax.block_until_ready(fn(x, y))
        times.append(time.perf_counter() - t0)
    values, grads = np.asarray(values), np.asarray(grads)
    ratios, cosines = [], []
    for b in range(len(coarse)):
        value, ref = exact_matching(coarse[b], truth[b])
        ratios.append(values[b] / value)
        cosines.append(cosine(grads[b], ref))
    return {
        "value_over_exact": float(np.mean(ratios)),
        "cosine": float(np.mean(cosines)),
        "cosine_min": float(np.min(cosines)),
        "seconds": float(np.median(times)),
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default="cpu-long")
    p.add_argument("--n", type=int, default=32, help="shapes")
    p.add_argument("--split", default="val", choices=("val", "test"))
    p.add_argument("--out", default="results/train_emd_gradient.json")
    args = p.parse_args(argv)
    if args.n < 1:
        p.error(f"--n must be >= 1, got {args.n}")
    coarse, truth = coarse_clouds(args.weights, args.n, args.split)
    rows = {r: measure(coarse, truth, r) for r in READOUTS}
    for r, row in rows.items():
        print(r, {k: round(v, 4) for k, v in row.items()})
    out = {"weights": args.weights, "n": args.n, "split": args.split, "readouts": rows}
    out["load_avg"] = round(os.getloadavg()[0], 2)
    pathlib.Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
