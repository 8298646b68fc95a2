"""Benchmark: the encoder-decoder training step (eq. 1) and inference, against plain PyTorch.

All in one process, since a shared machine's speed drifts:

* The real ED train step (`dpcgjax.train.ed.make_train_step`: forward, grad, Adam) for the
  `cpu` and `paper` presets: samples/s (median of steps after warm-up) and model FLOPs
  utilisation, FLOPs / step time / float32 matmul peak. The peak is the best `jnp.dot` of two
  square matrices, measured here before each section. Two FLOP counts are reported:
    - `xla`: XLA's cost analysis of the compiled step. It counts a loop body once (Sinkhorn's
      `lax.scan` over its sweeps, `lax.map` over pairs) and not at all the custom calls (the
      cKDTree kNN of chamfer is a `pure_callback`), so it is a lower bound on the work done.
    - `model`: the network's matmul FLOPs counted by hand (`flops.forward_matmul_flops`),
      times 3 for forward + backward, as MFU is usually quoted; the losses are not in it.
* Inference: one 16384-point completion (`complete_batch`, `paper` preset, batch 1, ED alone
  and ED + G) and clouds/s of the `cpu` preset at batch 8.
* The PyTorch reference (`benchmarks.torch_reference`, a straightforward CPU implementation
  of the same model and loss), its steps interleaved with the JAX steps: (a) paper sizes at
  batch 4, (b) half width, 1024 inputs, 512 coarse and 2048 dense points at batch 16.
* For the paper step, where the time goes: encoder, decoder, EMD, chamfer and Adam timed as
  separate jitted pieces on the same shapes.

    python -m benchmarks.bench_train [--quick] [--skip-torch] [--json PATH]

`--quick` runs the cpu preset only, with few steps and no torch (a smoke run). The results go
to results/bench_train.json (results/bench_train_quick.json with --quick).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import statistics
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from benchmarks.flops import Peak, forward_matmul_flops, timed, xla_flops
from dpcgjax import config as C
from dpcgjax.completion import complete_batch, decode, encode
from dpcgjax.models.autoencoder import AutoEncoder
from dpcgjax.models.decoder import FoldMLP, LocalFeatures, grid_2d
from dpcgjax.models.encoder import SelfAttention
from dpcgjax.models.generator import Generator
from dpcgjax.train.ed import create_train_state, make_train_step

REPO = pathlib.Path(__file__).resolve().parents[1]
TARGETS = {"paper_mfu": 0.40, "torch_speedup": 5.0, "completion_16384_s": 0.5}
# The project brief's figures for the torch reference (samples/s), the targets' baseline.
ISSUE_TORCH = {"paper_b4": 0.086, "half_b16": 2.3}
PAPER_BATCH = 4


# ----------------------------------------------------------------------------- inputs


def make_batch(batch: int, n_input: int, n_gt: int, seed: int = 0) -> dict:
    """Synthetic ED batch: ellipsoid surfaces and the half of each facing a random view.

    Returns:
      dict(partial [batch, n_input, 3], complete [batch, n_gt, 3]) float32 numpy arrays,
      inside the unit sphere like PCN-normalised clouds.
    """
    rng = np.random.default_rng(seed)
    radii = np.array([0.45, 0.3, 0.2])
    p = rng.normal(size=(batch, n_gt, 3))
    complete = p / np.linalg.norm(p, axis=-1, keepdims=True) * radii
    partial = np.empty((batch, n_input, 3))
    for b in range(batch):
        view = rng.normal(size=3)
        visible = complete[b][complete[b] @ view > 0]
        partial[b] = visible[rng.choice(len(visible), n_input, replace=len(visible) < n_input)]
    return {"partial": partial.astype(np.float32), "complete": complete.astype(np.float32)}


def half_width(cfg: C.EDConfig) -> C.EDConfig:
    """Case (b): every layer half as wide, 1024 inputs, 512 coarse and 2048 dense points (2x2
    grid)."""
    m = cfg.model
    halve = lambda widths: tuple(w // 2 for w in widths)
    model = dataclasses.replace(
        m,
        enc_mlp1=halve(m.enc_mlp1),
        enc_mlp2=halve(m.enc_mlp2),
        coarse_mlp=halve(m.coarse_mlp),
        local_mlp=halve(m.local_mlp),
        fold_mlp=halve(m.fold_mlp),
        n_coarse=512,
        grid_size=2,
    )
    data = dataclasses.replace(cfg.data, n_input=1024)
    return dataclasses.replace(cfg, name="half", model=model, data=data, batch_size=16, n_gt=2048)


# ----------------------------------------------------------------------------- timing


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages as a figure is taken: above the core count, the
    machine was shared and the figure reads low."""
    return [round(x, 2) for x in os.getloadavg()]


def interleaved(
    cases: dict[str, tuple[Callable[[], object], int]], rounds: int, desc: str
) -> dict[str, list[float]]:
    """Times several callables round-robin, so drifts in machine speed hit them alike.

    Args:
      cases: name -> (fn, calls per round); each fn must already be warm.
      rounds: number of rounds.
    Returns:
      name -> list of the seconds of each call.
    """
    times = {name: [] for name in cases}
    for _ in tqdm(range(rounds), desc=desc, unit="round", leave=False):
        for name, (fn, per_round) in cases.items():
            times[name] += [timed(fn) for _ in range(per_round)]
    return times


class JaxStep:
    """The real ED train step on a fixed batch, compiled once ahead of time; a call runs a step."""

    def __init__(self, cfg: C.EDConfig, batch: dict, params=None):
        self.cfg = cfg
        self.batch = jax.device_put(batch)
        self.state = create_train_state(cfg, jax.random.key(cfg.seed))
        if params is not None:
            self.state = self.state.replace(params=params)
        t0 = time.perf_counter()
        self.compiled = make_train_step(cfg).lower(self.state, self.batch).compile()
        self.compile_s = time.perf_counter() - t0
        self.flops_xla = xla_flops(self.compiled)
        self.flops_model = 3 * forward_matmul_flops(
            cfg.model, batch["partial"].shape[0], batch["partial"].shape[1]
        )
        self()  # warm-up

    def __call__(self) -> None:
        self.state, metrics = self.compiled(self.state, self.batch)
        jax.block_until_ready(metrics)


def step_record(name: str, step: JaxStep, times: list[float], peak: float) -> dict:
    """Samples/s and both MFUs of a JAX step from its timings."""
    t = statistics.median(times)
    b = step.batch["partial"].shape[0]
    return dict(
        case=name,
        framework="jax",
        batch=b,
        n_input=step.batch["partial"].shape[1],
        n_gt=step.batch["complete"].shape[1],
        n_dense=step.cfg.model.n_dense,
        steps=len(times),
        step_s=t,
        step_min_s=min(times),
        samples_per_s=b / t,
        compile_s=step.compile_s,
        flops_xla=step.flops_xla,
        flops_model=step.flops_model,
        peak_flops=peak,
        mfu_xla=step.flops_xla / t / peak,
        mfu_model=step.flops_model / t / peak,
        times_s=times,
        load_avg=load_average(),
    )


def torch_record(
    name: str, threads: int, batch: dict, times: list[float], issue: float | None
) -> dict:
    t = statistics.median(times)
    b = batch["partial"].shape[0]
    return dict(
        case=name,
        framework="torch",
        threads=threads,
        batch=b,
        steps=len(times),
        step_s=t,
        step_min_s=min(times),
        samples_per_s=b / t,
        issue_samples_per_s=issue,
        times_s=times,
        load_avg=load_average(),
    )


# ----------------------------------------------------------------------------- sections


def shipped_params(name: str):
    """The shipped weights of preset `name` (float32), or None where none are shipped. A random
    network's outputs bunch up, and the chamfer's kd-tree search then costs several times what
    it costs in training; trained outputs keep the step's time what a training run sees."""
    from dpcgjax.api import WEIGHTS_DIR, load_weights

    path = WEIGHTS_DIR / f"{name}.npz"
    if not path.exists():
        return None
    return jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), load_weights(path)[0])


def bench_step(name: str, cfg: C.EDConfig, batch_size: int, steps: int, peak: Peak) -> dict:
    """Samples/s and MFU of the ED train step of `cfg` at `batch_size`."""
    cfg = dataclasses.replace(cfg, batch_size=batch_size)
    n_gt = cfg.n_gt or 16384
    step = JaxStep(cfg, make_batch(batch_size, cfg.data.n_input, n_gt), shipped_params(name))
    peak.measure()
    times = interleaved({"jax": (step, 1)}, steps, desc=f"step[{name}]")["jax"]
    return step_record(name, step, times, peak.value)


def bench_vs_torch(
    name: str, cfg: C.EDConfig, rounds: int, jax_per_round: int, peak: Peak, issue: float
) -> list[dict]:
    """The JAX step and the torch reference on the same batch, interleaved; returns their records.

    Torch runs with 1 thread and with one per core, alternately: its OpenMP threads lose
    badly when other processes hold the cores, so the faster of the two is the reference.
    """
    from benchmarks import torch_reference

    n_gt = cfg.n_gt or 16384
    batch = make_batch(cfg.batch_size, cfg.data.n_input, n_gt, seed=1)
    step = JaxStep(cfg, batch)
    trainer = TorchTrainer(torch_reference, cfg)
    counts = sorted({1, os.cpu_count() or 1})
    trainer.step(batch, counts[-1])  # warm-up
    peak.measure()
    cases = {"jax": (step, jax_per_round)}
    for n in counts:
        cases[f"torch_{n}"] = (lambda n=n: trainer.step(batch, n), 1)
    times = interleaved(cases, rounds, desc=f"vs-torch[{name}]")
    return [
        step_record(name, step, times["jax"], peak.value),
        *(torch_record(name, n, batch, times[f"torch_{n}"], issue) for n in counts),
    ]


class TorchTrainer:
    """The torch reference `Trainer`; each step sets torch's thread count first."""

    def __init__(self, module, cfg: C.EDConfig):
        self.trainer = module.Trainer(
            cfg.model, lr=cfg.lr, alpha=float(cfg.alpha_values[0]), seed=cfg.seed
        )

    def step(self, batch: dict, threads: int) -> float:
        import torch

        torch.set_num_threads(threads)
        return self.trainer.step(batch["partial"], batch["complete"])


def bench_inference(name: str, cfg: C.EDConfig, batch_size: int, reps: int, with_g: bool) -> dict:
    """Seconds of one `complete_batch` call (median) and clouds/s; random weights."""
    batch = make_batch(batch_size, cfg.data.n_input, 16, seed=2)
    points = jax.device_put(batch["partial"])
    params = create_train_state(cfg, jax.random.key(0)).params
    gan_cfg = C.preset(cfg.name)[1] if cfg.name in C.PRESETS else C.GANConfig()
    g_params = None
    if with_g:
        g_params = Generator(gan_cfg, cfg.model.gfv_dim).init(
            jax.random.key(1), jnp.zeros((1, cfg.model.gfv_dim))
        )["params"]
    run = lambda: complete_batch(
        params, g_params, points, model_cfg=cfg.model, gan_cfg=gan_cfg if with_g else None
    )["dense"].block_until_ready()
    first = timed(run)
    times = interleaved({"infer": (run, 1)}, reps, desc=f"infer[{name}]")["infer"]
    t = statistics.median(times)
    return dict(
        case=name,
        model="ED+G" if with_g else "ED",
        batch=batch_size,
        n_input=cfg.data.n_input,
        n_dense=cfg.model.n_dense,
        time_s=t,
        time_min_s=min(times),
        clouds_per_s=batch_size / t,
        first_call_s=first,
        reps=reps,
        load_avg=load_average(),
    )


def profile_step(cfg: C.EDConfig, batch_size: int, reps: int) -> dict:
    """Seconds of each part of the ED step (forward + backward each), as separate jitted pieces.

    Every input is an argument of its jit (a closed-over array would be a constant that the
    losses' input checks cannot take). Returns name -> dict(time_s, flops_xla).
    """
    from dpcgjax.losses import chamfer, emd

    cfg = dataclasses.replace(cfg, batch_size=batch_size)
    batch = jax.device_put(make_batch(batch_size, cfg.data.n_input, cfg.n_gt or 16384, seed=3))
    params, model = create_train_state(cfg, jax.random.key(0)).params, cfg.model
    out = jax.jit(lambda p, x: AutoEncoder(model).apply({"params": p}, x))(params, batch["partial"])
    rng = np.random.default_rng(0)
    ct = {k: jnp.asarray(rng.normal(size=v.shape).astype(np.float32)) for k, v in out.items()}

    def enc_loss(p, x, ct_gfv):
        return jnp.vdot(encode(p, model, x), ct_gfv)

    def dec_loss(p, gfv, ct_coarse, ct_dense):
        coarse, dense = decode(p, model, gfv)
        return jnp.vdot(coarse, ct_coarse) + jnp.vdot(dense, ct_dense)

    def attention_loss(p, feats, ct_feats):
        return jnp.vdot(
            SelfAttention().apply({"params": p["encoder"]["attention"]}, feats), ct_feats
        )

    def local_loss(p, coarse, ct_local):
        return jnp.vdot(
            LocalFeatures(model).apply({"params": p["decoder"]["local"]}, coarse), ct_local
        )

    def fold_loss(p, terms, ct_dense):
        offsets = FoldMLP(tuple(model.fold_mlp)).apply({"params": p["decoder"]["fold"]}, *terms)
        return jnp.vdot(offsets, ct_dense.reshape(offsets.shape))

    feats = jnp.asarray(
        rng.normal(size=(batch_size, cfg.data.n_input, 2 * model.enc_mlp1[-1])).astype(np.float32)
    )
    local = LocalFeatures(model).apply({"params": params["decoder"]["local"]}, out["coarse"])
    grid = grid_2d(model.grid_size, model.grid_size, model.grid_scale)[None, None]
    terms = (grid, local[:, :, None], out["coarse"][:, :, None], out["gfv"][:, None, None])
    tx = optax.adam(1e-4)
    pieces = {
        "encoder": (jax.grad(enc_loss), (params, batch["partial"], ct["gfv"])),
        "  of it: attention": (jax.grad(attention_loss, argnums=(0, 1)), (params, feats, feats)),
        "decoder": (jax.grad(dec_loss), (params, out["gfv"], ct["coarse"], ct["dense"])),
        "  of it: local": (jax.grad(local_loss), (params, out["coarse"], jnp.ones_like(local))),
        "  of it: fold": (jax.grad(fold_loss), (params, terms, ct["dense"])),
        "emd_coarse": (
            jax.grad(lambda c, g: emd(c, g, mode="train").mean()),
            (out["coarse"], batch["complete"][:, : model.n_coarse]),
        ),
        "chamfer_dense": (
            jax.grad(lambda d, g: chamfer(d, g, "paper").mean()),
            (out["dense"], batch["complete"]),
        ),
        "adam": (
            lambda g, s, p: optax.apply_updates(p, tx.update(g, s, p)[0]),
            (params, tx.init(params), params),
        ),
    }
    fns, flops = {}, {}
    for name, (fn, args) in pieces.items():
        compiled = jax.jit(fn).lower(*args).compile()
        flops[name] = xla_flops(compiled)
        fns[name] = (_bind(compiled, args), 1)
        fns[name][0]()  # warm-up
    times = interleaved(fns, reps, desc=f"profile[{cfg.name}]")
    return {
        name: dict(time_s=statistics.median(t), flops_xla=flops[name]) for name, t in times.items()
    }


def _bind(compiled, args):
    return lambda: jax.block_until_ready(compiled(*args))


# ----------------------------------------------------------------------------- report


NOTES = [
    "flops_xla counts a loop body once (Sinkhorn's lax.scan over sweeps, lax.map over pairs) "
    "and omits custom calls (chamfer's cKDTree kNN is a pure_callback): a lower bound on the "
    "step's work",
    "flops_model = 3 x the network's forward matmul FLOPs (forward_matmul_flops); losses not "
    "included",
    "the cpu step starts from the shipped cpu weights, the others from random weights: times "
    "depend on them only through the kNN searches, which random outputs slow down",
    "load_avg: the 1/5/15-minute load averages as each figure was taken (2 cores: above 2, the "
    "machine was shared)",
]


def run(
    quick: bool = False, skip_torch: bool = False, save: Callable[[dict], None] | None = None
) -> dict:
    """Runs every section; returns the results (seconds, samples/s, FLOPs, ratios).

    Args:
      quick: the cpu preset only, few steps, no torch.
      skip_torch: leave out the PyTorch reference.
      save: called with the results so far after each section, so a failure late in a long
        run keeps what was measured.
    """
    peak = Peak(quick)
    peak.measure()
    cpu, _ = C.preset("cpu")
    paper, _ = C.preset("paper")
    res = {
        "quick": quick,
        "complete": False,
        "jax": jax.__version__,
        "cpu_count": os.cpu_count(),
        "train": [],
        "torch": [],
        "inference": [],
        "profile": {},
        "notes": list(NOTES),
    }

    def section_done():
        res["peak_flops"], res["peak_samples"] = peak.value, peak.samples
        res["checks"] = targets(res)
        if save is not None:
            save(res)

    res["train"].append(bench_step("cpu", cpu, cpu.batch_size, 2 if quick else 7, peak))
    res["inference"].append(bench_inference("cpu", cpu, 8, 3 if quick else 7, with_g=False))
    if not quick:
        for with_g in (False, True):
            res["inference"].append(bench_inference("paper", paper, 1, 7, with_g=with_g))
    section_done()
    torch_ok = not (quick or skip_torch)
    if torch_ok:
        try:
            import torch  # noqa: F401
        except ImportError:
            torch_ok = False
            res["notes"].append(
                "torch is not installed: pip install -e '.[torchref]' (torch==2.13.0, CPU) "
                "for the reference comparison"
            )
    if not quick:
        paper_b = dataclasses.replace(paper, batch_size=PAPER_BATCH)
        if torch_ok:
            for name, cfg, rounds, issue in (
                ("paper", paper_b, 3, ISSUE_TORCH["paper_b4"]),
                ("half", half_width(paper), 5, ISSUE_TORCH["half_b16"]),
            ):
                jax_rec, *torch_recs = bench_vs_torch(
                    name, cfg, rounds=rounds, jax_per_round=2, peak=peak, issue=issue
                )
                res["train"].append(jax_rec)
                res["torch"] += torch_recs
                section_done()
        else:
            res["train"].append(bench_step("paper", paper_b, PAPER_BATCH, 5, peak))
        for name, cfg in (("paper", paper_b), ("half", half_width(paper))):
            res["profile"][name] = dict(
                batch=cfg.batch_size,
                peak_flops=peak.measure(),
                parts=profile_step(cfg, cfg.batch_size, reps=3),
                load_avg=load_average(),
            )
            section_done()
    res["complete"] = True
    section_done()
    return res


def targets(res: dict) -> dict:
    """`TARGETS` against what was measured (None where a number was not measured)."""
    train = {r["case"]: r for r in res["train"]}
    torch = {}
    for r in res["torch"]:
        torch.setdefault(r["case"], []).append(r)
    infer = [r for r in res["inference"] if r["case"] == "paper" and r["batch"] == 1]
    out = {}
    if "paper" in train:
        out["paper_mfu_xla"] = dict(value=train["paper"]["mfu_xla"], target=TARGETS["paper_mfu"])
        out["paper_mfu_model"] = dict(
            value=train["paper"]["mfu_model"], target=TARGETS["paper_mfu"]
        )
    for case, recs in torch.items():
        best = max(recs, key=lambda r: r["samples_per_s"])
        out[f"torch_speedup_{case}"] = dict(
            value=train[case]["samples_per_s"] / best["samples_per_s"],
            target=TARGETS["torch_speedup"],
            torch_threads=best["threads"],
            by_fastest_steps=min(r["step_min_s"] for r in recs) / train[case]["step_min_s"],
        )
    for r in infer:
        out[f"completion_16384_{r['model']}_s"] = dict(
            value=r["time_s"], target=TARGETS["completion_16384_s"], lower_is_better=True
        )
    for v in out.values():
        v["met"] = (
            v["value"] <= v["target"] if v.get("lower_is_better") else v["value"] >= v["target"]
        )
    return out


def format_report(res: dict) -> str:
    gf = 1e9
    lines = [
        f"float32 matmul peak (best jnp.dot): {res['peak_flops'] / gf:.1f} GFLOP/s "
        f"(samples {', '.join(f'{s / gf:.0f}' for s in res['peak_samples'])})",
        "",
        "ED train step (forward + grad + Adam)",
        f"{'case':>6} {'fw':>5} {'B':>3} {'step s':>8} {'samples/s':>9} {'GFLOP xla':>9} "
        f"{'GFLOP mdl':>9} "
        f"{'MFU xla':>7} {'MFU mdl':>7} {'compile s':>9} {'load':>5}",
    ]
    for r in res["train"]:
        lines.append(
            f"{r['case']:>6} {'jax':>5} {r['batch']:>3} {r['step_s']:>8.3f} "
            f"{r['samples_per_s']:>9.3f} "
            f"{r['flops_xla'] / gf:>9.1f} {r['flops_model'] / gf:>9.1f} {r['mfu_xla']:>7.1%} "
            f"{r['mfu_model']:>7.1%} {r['compile_s']:>9.1f} {r.get('load_avg', ['-'])[0]:>5}"
        )
    for r in res["torch"]:
        lines.append(
            f"{r['case']:>6} {'torch':>5} {r['batch']:>3} {r['step_s']:>8.3f} "
            f"{r['samples_per_s']:>9.3f}"
            f"   ({r['threads']} thread(s); issue's figure {r['issue_samples_per_s']} samples/s)"
        )
    lines += [
        "",
        "Inference (complete_batch, random weights)",
        f"{'case':>6} {'model':>5} {'B':>3} {'dense':>6} {'time s':>8} {'clouds/s':>8} "
        f"{'first call s':>12}",
    ]
    for r in res["inference"]:
        lines.append(
            f"{r['case']:>6} {r['model']:>5} {r['batch']:>3} {r['n_dense']:>6} {r['time_s']:>8.3f} "
            f"{r['clouds_per_s']:>8.2f} {r['first_call_s']:>12.1f}"
        )
    for case, prof in res["profile"].items():
        lines += [
            "",
            f"{case} step by part (batch {prof['batch']}, forward + backward each, separate jits; "
            f"% of peak against {prof['peak_flops'] / gf:.0f} GFLOP/s)",
        ]
        parts = prof["parts"]
        total = sum(p["time_s"] for name, p in parts.items() if not name.startswith(" "))
        for name, p in parts.items():
            lines.append(
                f"{name:>20} {p['time_s']:>8.3f} s {p['time_s'] / total:>6.1%}   "
                f"{p['flops_xla'] / gf:>8.1f} GFLOP (xla) "
                f"{p['flops_xla'] / p['time_s'] / prof['peak_flops']:>6.1%}"
            )
        lines.append(f"{'sum':>20} {total:>8.3f} s (parts not indented)")
    if res["checks"]:
        lines += ["", "Targets"]
        for name, c in res["checks"].items():
            op = "<=" if c.get("lower_is_better") else ">="
            extra = (
                f"  (fastest steps: {c['by_fastest_steps']:.2f}x)"
                if "by_fastest_steps" in c
                else ""
            )
            lines.append(
                f"{name:>28} {c['value']:>9.3f} (target {op} {c['target']}) "
                f"{'met' if c['met'] else 'MISSED'}{extra}"
            )
    lines += ["", *(f"note: {n}" for n in res["notes"])]
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="cpu preset only, few steps, no torch")
    parser.add_argument("--skip-torch", action="store_true", help="leave out the PyTorch reference")
    parser.add_argument(
        "--json",
        default=None,
        help="results file (default results/bench_train.json, or results/bench_train_quick.json)",
    )
    args = parser.parse_args(argv)
    path = pathlib.Path(
        args.json
        or REPO / "results" / ("bench_train_quick.json" if args.quick else "bench_train.json")
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    res = run(
        quick=args.quick,
        skip_torch=args.skip_torch,
        save=lambda r: path.write_text(json.dumps(r, indent=2)),
    )
    print(format_report(res))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
