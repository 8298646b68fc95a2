"""Benchmark: today's encoder-decoder train step against the step at an older commit (by
default bd947a6), side by side in one run.

The older tree is a `git worktree` of that commit. Every case runs in its own interpreter (its
own JAX state) on the same saved batches, from the same shipped `cpu` weights, and the cases
alternate round by round, so that a drift in the machine's speed falls on all of them:

* `bd947a6`: the `cpu` preset's step at the commit;
* `HEAD`: the `cpu` preset's step today;
* `HEAD, train_grid=4`: today's step with the training-only shortcut that folds a random 4 of
  the 16 grid offsets per step (`EDConfig.train_grid`; the shipped model folds all 16).

    python -m benchmarks.bench_vs_commit [--commit bd947a6] [--rounds 2] [--steps 6]

Uses the embedded set (built first if absent, as training does). Writes
results/bench_vs_commit.{json,md}.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Sequence

import numpy as np
from tqdm.auto import tqdm

REPO = pathlib.Path(__file__).resolve().parents[1]
BASELINE = "bd947a6"

# Runs inside either tree: only APIs that both have (preset, create_train_state,
# make_train_step, load_weights). argv: spec JSON (weights None: a random init), batches .npz.
# Prints one JSON line.
CHILD = r"""
import dataclasses, json, sys, time
import jax, jax.numpy as jnp, numpy as np
from dpcgjax import api, config as C
from dpcgjax.train import ed

spec = json.loads(sys.argv[1])
cfg = dataclasses.replace(C.preset(spec["preset"])[0], **spec["overrides"])
state = ed.create_train_state(cfg, jax.random.key(0))
if spec["weights"]:
    params = api.load_weights(api.resolve_checkpoint(spec["weights"]))[0]
    state = state.replace(params=jax.tree.map(jnp.asarray, params))
step = ed.make_train_step(cfg)
with np.load(sys.argv[2]) as z:
    batches = [{"partial": z["partial"][i], "complete": z["complete"][i]}
               for i in range(len(z["partial"]))]
times = []
for b in batches:
    t = time.perf_counter()
    state, metrics = step(state, b)
    jax.block_until_ready(metrics)
    times.append(time.perf_counter() - t)
print(json.dumps({"times": times[1:], "first": times[0], "loss": float(metrics["loss"])}))
"""


def worktree(commit: str) -> pathlib.Path:
    """A detached worktree of `commit` (made once, reused)."""
    path = pathlib.Path(tempfile.gettempdir()) / f"dpcgjax-{commit}"
    if not (path / "dpcgjax").is_dir():
        subprocess.run(
            ["git", "-C", str(REPO), "worktree", "add", "--detach", str(path), commit],
            check=True,
            capture_output=True,
        )
    return path


def save_batches(path: pathlib.Path, steps: int) -> dict:
    """`steps` + 1 training batches of the `cpu` preset (the first one compiles)."""
    from dpcgjax import config as C
    from dpcgjax.data.pcn import load_packed
    from dpcgjax.train import ed

    cfg = C.preset("cpu")[0]
    packed = load_packed(ed.resolve_data(cfg), "train")
    it = ed.batches_from(packed, cfg, 100)
    batches = [next(it) for _ in range(steps + 1)]
    np.savez(path, **{k: np.stack([b[k] for b in batches]) for k in ("partial", "complete")})
    return {"batch_size": cfg.batch_size, "n_input": cfg.data.n_input}


def run_case(tree: pathlib.Path, spec: dict, batches: pathlib.Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run(
        [sys.executable, "-c", CHILD, json.dumps(spec), str(batches)],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
    )
    if out.returncode != 0:
        tail = out.stderr.strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(f"{spec['label']} failed: {tail[0]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def cases(commit: str, presets: Sequence[str] = ()) -> list[tuple[pathlib.Path, dict]]:
    """The cases: the commit's `cpu` step, today's, today's with train_grid=4, and today's
    step of each preset in `presets` (its compute settings, on the same batches)."""
    old = {"label": commit, "preset": "cpu", "overrides": {}, "weights": "cpu"}
    head = {"label": "HEAD", "preset": "cpu", "overrides": {}, "weights": "cpu"}
    grid = {**head, "label": "HEAD, train_grid=4", "overrides": {"train_grid": 4}}
    extra = [(REPO, {**head, "label": f"HEAD, {name}", "preset": name}) for name in presets]
    return [(worktree(commit), old), (REPO, head), (REPO, grid), *extra]


def step_flops(spec: dict, batch_size: int, n_input: int) -> int:
    """Model matmul FLOPs of one train step (forward + backward = 3x the forward) of a case."""
    from benchmarks.flops import forward_matmul_flops
    from dpcgjax import config as C

    cfg = dataclasses.replace(C.preset(spec["preset"])[0], **spec["overrides"])
    return 3 * forward_matmul_flops(cfg.model, batch_size, n_input, cfg.train_grid)


def peaks() -> dict[str, float]:
    """The float32 and bfloat16 matmul peaks (FLOP/s), measured here between the cases."""
    import jax.numpy as jnp

    from benchmarks.flops import matmul_peak

    return {
        "float32": matmul_peak(2048, reps=4, dtype=jnp.float32),
        "bfloat16": matmul_peak(2048, reps=4, dtype=jnp.bfloat16),
    }


def run(commit: str, rounds: int, steps: int, presets: Sequence[str] = ()) -> dict:
    todo = cases(commit, presets)
    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / "batches.npz"
        shape = save_batches(path, steps)
        times: dict[str, list[float]] = {spec["label"]: [] for _, spec in todo}
        loads: dict[str, list[float]] = {spec["label"]: [] for _, spec in todo}
        peak: dict[str, float] = {"float32": 0.0, "bfloat16": 0.0}
        with tqdm(total=rounds * len(todo), desc="bench_vs_commit") as bar:
            for _ in range(rounds):
                for kind, value in peaks().items():  # the best of the rounds is the peak
                    peak[kind] = max(peak[kind], value)
                for tree, spec in todo:
                    loads[spec["label"]].append(round(os.getloadavg()[0], 2))
                    times[spec["label"]] += run_case(tree, spec, path)["times"]
                    bar.update()
    ref = statistics.median(times[commit])
    rows = []
    for _, spec in todo:
        med = statistics.median(times[spec["label"]])
        flops = step_flops(spec, shape["batch_size"], shape["n_input"])
        rows.append(
            {
                "case": spec["label"],
                "step_s": round(med, 3),
                "samples_per_s": round(shape["batch_size"] / med, 3),
                "speedup": round(ref / med, 3),
                "model_gflop": round(flops / 1e9, 2),
                "mfu_float32": round(flops / med / peak["float32"], 4),
                "mfu_bfloat16": round(flops / med / peak["bfloat16"], 4),
                "load_avg": loads[spec["label"]],
            }
        )
    peak_gflops = {k: round(v / 1e9, 1) for k, v in peak.items()}
    return {
        "commit": commit,
        "rounds": rounds,
        "steps": steps,
        **shape,
        "peak_gflops": peak_gflops,
        "rows": rows,
    }


def format_report(res: dict) -> str:
    lines = [
        f"# The `cpu` train step against {res['commit']}",
        "",
        f"Batch {res['batch_size']}, {res['n_input']} input points, the shipped `cpu` weights, "
        f"the same {res['steps']} timed batches per round ({res['rounds']} rounds, the cases "
        "alternating, each in its own interpreter); the median step. MFU: the model's matmul "
        "FLOPs (3x the forward's, the folding subset counted as folded) over the step time, "
        "against the float32 and the bfloat16 matmul peak (a 2048^2 matmul, float32 "
        f"accumulation) measured in the same run: {res['peak_gflops']['float32']:.0f} and "
        f"{res['peak_gflops']['bfloat16']:.0f} GFLOP/s.",
        "",
        "| case | step (s) | samples/s | speed-up | MFU (f32 peak) | MFU (bf16 peak) | "
        "load average at each start |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        load = ", ".join(f"{x:.1f}" for x in r["load_avg"])
        lines.append(
            f"| {r['case']} | {r['step_s']:.2f} | {r['samples_per_s']:.2f} | "
            f"{r['speedup']:.2f}x | {100 * r['mfu_float32']:.1f} % | "
            f"{100 * r['mfu_bfloat16']:.1f} % | {load} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--commit", default=BASELINE)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--steps", type=int, default=6, help="timed steps per case and round")
    p.add_argument(
        "--preset",
        action="append",
        default=[],
        help="also time today's step of this preset (its matmul dtype and folding subset); "
        "repeatable, e.g. --preset cpu-fast",
    )
    p.add_argument("--out", default=str(REPO / "results"))
    args = p.parse_args(argv)
    for name in args.preset:
        from dpcgjax import config as C

        if name not in C.PRESETS:
            p.error(f"--preset {name!r}: choose one of {sorted(C.PRESETS)}")
    res = run(args.commit, args.rounds, args.steps, args.preset)
    out = pathlib.Path(args.out)
    (out / "bench_vs_commit.json").write_text(json.dumps(res, indent=2) + "\n")
    (out / "bench_vs_commit.md").write_text(format_report(res))
    print(format_report(res))


if __name__ == "__main__":
    main()
