"""Completion-like EMD test pairs at the paper's 16384 points, and their subsets.

Five kinds, each (x, y) with y a test shape's 16384-point ground truth from data/synthetic:

* `good`: the shipped `cpu-long` model's completion of the shape's partial.
* `blob`: the under-trained `cpu` model's completion of a hard shape (a lamp).
* `wrong`: `cpu-long`'s completion of another category's partial (a chair against a car).
* `partial`: the partial itself, resampled to 16384 points.
* `surface`: two independent 16384-point samples of one synthetic mesh.

    python -m benchmarks.emd_pairs [--out /tmp/emd_pairs] [--lsa 2048 4096 16384]

writes one npz per kind (x, y at 16384) and, with --lsa, the exact LSA value of each size
(the pair's first n points: both clouds are stored in a random order) into the npz.
"""

from __future__ import annotations

import argparse
import pathlib
import time

import numpy as np

N = 16384
KINDS = ("good", "blob", "wrong", "partial", "surface")
DATA = pathlib.Path("data/synthetic/test")
# The test shapes of each kind: (model, partial's category/name, truth's category/name).
SOURCES = {
    "good": ("cpu-long", "02958343/syn_car_00180", "02958343/syn_car_00180"),
    "blob": ("cpu", "03636649/syn_lamp_00181", "03636649/syn_lamp_00181"),
    "wrong": ("cpu-long", "03001627/syn_chair_00182", "02958343/syn_car_00180"),
    "partial": (None, "02958343/syn_car_00183", "02958343/syn_car_00183"),
}


def _truth(name: str) -> np.ndarray:
    from dpcgjax.io import read_points

    return read_points(DATA / "complete" / f"{name}.pcd")


def _partial(name: str) -> np.ndarray:
    from dpcgjax.io import read_points

    return read_points(sorted((DATA / "partial" / name).glob("*.pcd"))[0])


def build_pair(kind: str) -> tuple[np.ndarray, np.ndarray]:
    """The pair of `kind` (see the module) -> x, y: [16384, 3] float32, each in a fixed random
    order, so that their first n points are independent uniform subsets."""
    if kind == "surface":
        from dpcgjax.data.synthetic import make_mesh, sample_complete

        mesh = make_mesh("car", np.random.default_rng(12))
        x, y = sample_complete(mesh, N, 1), sample_complete(mesh, N, 2)
    else:
        model, part, truth = SOURCES[kind]
        partial, y = _partial(part), _truth(truth)
        if model is None:
            from dpcgjax.points import resample

            x = resample(partial, N, np.random.default_rng(0))
        else:
            import dpcgjax

            x = dpcgjax.load(model).complete(partial)
    rng = np.random.default_rng(KINDS.index(kind))
    x = np.asarray(x, np.float32)[rng.permutation(N)]
    y = np.asarray(y, np.float32)[rng.permutation(N)]
    return x, y


def lsa(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Exact EMD by scipy's LSA in float64 -> (value, seconds)."""
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial.distance import cdist

    t0 = time.perf_counter()
    cost = cdist(x.astype(np.float64), y.astype(np.float64))
    r, c = linear_sum_assignment(cost)
    value = float(cost[r, c].mean())
    del cost
    return value, time.perf_counter() - t0


def load_pair(root: pathlib.Path, kind: str, n: int = N):
    """(x, y) of `kind` at n points from a saved npz, with its LSA value and the wall seconds
    that solve took (each None if not cached)."""
    with np.load(root / f"{kind}.npz") as f:
        ref, sec = (f[k].item() if k in f else None for k in (f"lsa_{n}", f"lsa_s_{n}"))
        return f["x"][:n], f["y"][:n], ref, sec


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="/tmp/emd_pairs")
    parser.add_argument("--kinds", nargs="*", default=list(KINDS))
    parser.add_argument("--lsa", nargs="*", type=int, default=[], help="sizes to solve exactly")
    args = parser.parse_args(argv)
    root = pathlib.Path(args.out)
    root.mkdir(parents=True, exist_ok=True)
    for kind in args.kinds:
        path = root / f"{kind}.npz"
        data = dict(np.load(path)) if path.exists() else {}
        if "x" not in data:
            data["x"], data["y"] = build_pair(kind)
        for n in args.lsa:
            if f"lsa_{n}" not in data:
                value, sec = lsa(data["x"][:n], data["y"][:n])
                data[f"lsa_{n}"], data[f"lsa_s_{n}"] = value, sec
                print(f"{kind} n={n}: LSA {value:.6f} in {sec:.1f} s", flush=True)
            np.savez(path, **data)
        np.savez(path, **data)


if __name__ == "__main__":
    main()
