"""How long a preset's runs take here: each encoder-decoder's training rate, its validation's
cost and the GAN's, measured in one process by short real runs, and the whole plan's estimate.

    python -m experiments.plan [--config tables] [--steps 20] [--rounds 2] [--gan]

Each model trains `--steps` steps a round with the preset's own step (`ed.train_and_evaluate`
on the preset's config, shortened, in a temporary folder), the rounds in alternating order
(A..E, E..A) so that a drifting load weighs on all alike; a round's first logged rate holds
its compilation and is left out. The rates are also given as ratios against N-DPC's. One
validation (the preset's validation items, raw parameters) is timed per model. With `--gan`,
a short GAN run on the N-DPC measures the feature encoding (per view) and the GAN step (pairs/s).
The estimate adds, per encoder-decoder, samples / rate and its validations (raw and EMA at each
`eval_every`); per GAN run, its views' encoding and epochs x views / rate; then the classifier
and the experiments' scoring as given by `--classifier-min` and `--scoring-min`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import statistics
import tempfile
import time

from dpcgjax import config as C
from dpcgjax.train import flags
from experiments import registry
from experiments.train_all import ED_NAMES, ED_ORDER


def train_rates(rows: list[dict], begin: int) -> list[float]:
    """The samples/s of the train rows after step `begin`, less the first (its compilation)."""
    rates = [r["samples_per_s"] for r in rows if r["split"] == "train" and r["step"] > begin]
    return rates[1:]


def time_ed(runs: registry.Runs, decoder: str, workdir: pathlib.Path, steps: int) -> list[float]:
    """Trains `decoder` on to `steps` steps in `workdir` (resuming) and returns the round's
    clean rates."""
    from dpcgjax.train import ed, loop

    cfg = dataclasses.replace(
        runs.ed_config(decoder), num_steps=steps, eval_every=10**6, ckpt_every=10**6, n_val=8
    )
    begin = 0
    if (workdir / "metrics.jsonl").exists():
        begin = max(r["step"] for r in loop.read_metrics(workdir / "metrics.jsonl"))
    ed.train_and_evaluate(cfg, workdir)
    return train_rates(loop.read_metrics(workdir / "metrics.jsonl"), begin)


def time_validation(runs: registry.Runs, decoder: str, workdir: pathlib.Path) -> float:
    """Seconds of one validation of the run in `workdir` on the preset's validation items
    (warm: the second of two)."""
    from dpcgjax.train.ed import load_ed
    from experiments.learning_curve import validation_score

    params, cfg = load_ed(workdir)
    full = runs.ed_config(decoder)
    validation_score(params, cfg.model, full)
    t0 = time.perf_counter()
    validation_score(params, cfg.model, full)
    return time.perf_counter() - t0


def time_gan(runs: registry.Runs, ed_dir: pathlib.Path, workdir: pathlib.Path) -> dict:
    """A short GAN run on `ed_dir`: seconds per encoded view and the step's pairs/s."""
    from dpcgjax.train import gan, loop

    _, cfg = C.preset(runs.preset)
    views = 512
    short = dataclasses.replace(cfg, epochs=10, max_pairs=views, n_val=8, eval_every=10**6)
    summary = gan.train_and_evaluate(short, workdir, ed_dir, runs.data)
    rates = train_rates(loop.read_metrics(workdir / "metrics.jsonl"), 0)
    return {
        "s_per_view": summary["feature_cache_s"] / views,
        "pairs_per_s": statistics.median(rates) if rates else None,
        "views": cfg.max_pairs,
        "epochs": cfg.epochs,
    }


def estimate(res: dict, cfg: C.EDConfig, n_gans: int, extra_min: float) -> dict:
    """Hours per part and in all, from the measured rates (`res`)."""
    samples = cfg.num_steps * cfg.batch_size
    evals = 2 * (cfg.num_steps // cfg.eval_every)  # raw and EMA at every evaluation
    eds = {
        m: (samples / r["samples_per_s"] + evals * r["validation_s"]) / 3600
        for m, r in res["ed"].items()
    }
    out = {"ed_h": eds, "eds_h": sum(eds.values())}
    if res.get("gan") and res["gan"]["pairs_per_s"]:
        g = res["gan"]
        one = (g["views"] * g["s_per_view"] + g["epochs"] * g["views"] / g["pairs_per_s"]) / 3600
        out |= {"gan_h": one, "gans_h": n_gans * one}
    out["total_h"] = out["eds_h"] + out.get("gans_h", 0.0) + extra_min / 60
    return out


def run(args) -> dict:
    runs = registry.Runs(preset=args.config, data=args.data, matmul_dtype=args.matmul_dtype)
    decoders = [d for d in ED_ORDER if ED_NAMES[d] in registry.parse_models(args.models)]
    root = pathlib.Path(args.workdir or tempfile.mkdtemp(prefix="dpcgjax-plan-"))
    rates: dict[str, list[float]] = {d: [] for d in decoders}
    for r in range(args.rounds):
        for d in decoders if r % 2 == 0 else decoders[::-1]:
            rates[d] += time_ed(runs, d, root / f"ed-{d}", args.steps * (r + 1))
    res: dict = {"config": args.config, "steps_per_round": args.steps, "rounds": args.rounds}
    res["ed"] = {
        ED_NAMES[d]: {
            "samples_per_s": statistics.median(rates[d]),
            "rates": rates[d],
            "validation_s": time_validation(runs, d, root / f"ed-{d}"),
        }
        for d in decoders
    }
    if "ned" in res["ed"]:
        for r in res["ed"].values():
            r["vs_ned"] = r["samples_per_s"] / res["ed"]["ned"]["samples_per_s"]
    if args.gan:
        res["gan"] = time_gan(runs, root / "ed-ndpc", root / "gan")
    cfg, _ = C.preset(args.config)
    res["estimate"] = estimate(res, cfg, args.gan_runs, args.classifier_min + args.scoring_min)
    print(json.dumps(res, indent=2))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return res


def build_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="tables", choices=sorted(C.PRESETS))
    p.add_argument("--data", default=None, help="dataset root (default: the embedded set)")
    p.add_argument("--models", default="fc,folding,topnet,pcn,ned", help="encoder-decoders")
    flags.add_matmul_dtype(p)
    p.add_argument("--steps", type=registry.loop.positive_int, default=20, help="steps a round")
    p.add_argument("--rounds", type=registry.loop.positive_int, default=2)
    p.add_argument("--gan", action="store_true", help="also time a short GAN run")
    p.add_argument("--gan-runs", type=flags.count(0), default=5, help="GAN runs in the plan")
    p.add_argument("--classifier-min", type=float, default=0.0, help="classifier minutes")
    p.add_argument("--scoring-min", type=float, default=0.0, help="the experiments' scoring")
    p.add_argument("--workdir", default=None, help="folder of the timing runs (default: temp)")
    p.add_argument("--json", default=None, help="also write the results here")
    args = p.parse_args(argv)
    if args.steps < 20 or args.steps % 10:
        raise ValueError("--steps must be a multiple of 10, at least 20 (rates are logged per 10)")
    return args


def main(argv=None) -> None:
    registry.cli(run, build_args, argv)


if __name__ == "__main__":
    main()
