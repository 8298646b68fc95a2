"""Trains every run the paper's tables need for one preset, in order, skipping finished ones.

    python -m experiments.train_all [--config tables] [--jobs ed,gan,...] [--list]

The order: the tables' encoder-decoders (N-DPC, FC, Folding, TopNet, PCN: `experiments.curves`
can judge their budget once they are done), then DPCG-Net's GAN on the N-DPC, the ablation's
retrains (Tables V, VI) and the classifier (Table VII). Each job is the call the experiments
make (`registry.ensure_ed`, `registry.ensure_gan`, `classification.classifier_for`), in the
folders they read (`runs/ed-<preset>[-<decoder>]`, `runs/gan-<preset>[-<loss>-d<d>]`,
`runs/classifier-<preset>`), so `make reproduce` finds them all trained.

A SIGTERM (or Ctrl-C) stops the running job after its step, with its checkpoint saved; the
same command goes on from there (finished runs are skipped, the stopped one resumes). Meant to
run in the background:

    nohup python -m experiments.train_all --config tables > runs/train_all-tables.log 2>&1 &
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

from tqdm.auto import tqdm

from dpcgjax import config as C
from dpcgjax.exits import Interrupted
from dpcgjax.train import flags, trainer
from experiments import registry

ED_ORDER = ("ndpc", "fc", "folding", "topnet", "pcn")  # N-DPC first: the GANs freeze it
ED_NAMES = {"ndpc": "ned", "fc": "fc", "folding": "folding", "topnet": "topnet", "pcn": "pcn"}


@dataclass(frozen=True)
class Job:
    """One training run: its name (`ed-fc`, `gan-l1-d128`, `classifier`), folder and trainer."""

    name: str
    workdir: pathlib.Path
    train: Callable[[], object]


def jobs(runs: registry.Runs) -> list[Job]:
    """Every run the tables of `runs.preset` read, in training order."""
    from experiments import ablation, classification

    out = [
        Job(
            f"ed-{ED_NAMES[d]}",
            runs.ed_dir(d),
            lambda d=d: registry.ensure_ed(runs, d),
        )
        for d in ED_ORDER
    ]
    chunk = C.preset(runs.preset)[1].chunk
    retrains = ablation.variants(list(ablation.LOSS_COLUMN), ablation.default_chunks(chunk), chunk)
    # the default run (L1, the preset's d) first: it is DPCG-Net itself
    retrains.sort(key=lambda v: v != ("l1", chunk))
    out += [
        Job(
            f"gan-{ablation.variant_key(loss, d)}",
            runs.gan_dir(loss, d),
            lambda loss=loss, d=d: registry.ensure_gan(runs, loss, d),
        )
        for loss, d in retrains
    ]
    if runs.preset in C.CLASSIFIER_PRESETS:
        out.append(
            Job(
                "classifier",
                runs.root / f"classifier-{runs.preset}",
                lambda: classification.classifier_for(runs, runs.preset),
            )
        )
    return out


def status(job: Job) -> str:
    """ "done", "resumes at step S", "started" (a folder without a checkpoint) or "missing"."""
    from dpcgjax.train import loop

    if trainer.finished(job.workdir):
        return "done"
    if loop.has_checkpoint(job.workdir):
        rows = []
        if (job.workdir / "metrics.jsonl").exists():
            rows = loop.read_metrics(job.workdir / "metrics.jsonl", drop_torn=True)
        return f"resumes after step {rows[-1]['step']}" if rows else "resumes"
    return "started" if job.workdir.exists() else "missing"


def select(all_jobs: list[Job], names: str | None) -> list[Job]:
    """The jobs `--jobs` names (a name, or a prefix such as `ed` or `gan`), in training order."""
    if not names:
        return all_jobs
    wanted = [n.strip() for n in names.split(",") if n.strip()]
    match = lambda j, n: j.name == n or j.name.startswith(n + "-")
    bad = [n for n in wanted if not any(match(j, n) for j in all_jobs)]
    if bad or not wanted:
        raise ValueError(
            f"--jobs: unknown job(s) {bad or names!r}; expected a comma-separated subset of "
            f"{','.join(j.name for j in all_jobs)} (or the prefixes ed, gan)"
        )
    return [j for j in all_jobs if any(match(j, n) for n in wanted)]


def run(args) -> dict:
    runs = registry.runs_from(args)
    todo = select(jobs(runs), args.jobs)
    states = {j.name: status(j) for j in todo}
    for j in todo:
        print(f"[train_all] {j.name:<16} {str(j.workdir):<40} {states[j.name]}")
    if args.list:
        return states
    walls = {}
    bar = tqdm(todo, desc=f"train_all[{args.config}]", unit="run", dynamic_ncols=True)
    for j in bar:
        bar.set_postfix_str(j.name)
        if states[j.name] == "done":
            continue
        t0 = time.perf_counter()
        try:
            j.train()
        except Interrupted as e:
            bar.close()
            print(
                f"\n[train_all] interrupted in {j.name} (step {e.step} saved in {j.workdir}); "
                "re-run the same command to go on",
                file=sys.stderr,
            )
            raise SystemExit(128 + int(e.signum)) from None
        walls[j.name] = time.perf_counter() - t0
        bar.write(f"[train_all] {j.name} done in {walls[j.name] / 60:.1f} min: {j.workdir}")
    bar.close()
    left = [j.name for j in todo if not trainer.finished(j.workdir)]
    print(f"[train_all] {len(todo) - len(left)} of {len(todo)} runs finished")
    return {"trained": walls, "left": left}


def build_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="tables", choices=sorted(C.PRESETS), help="preset")
    p.add_argument("--runs", default="runs", help="folder of the training runs")
    p.add_argument(
        "--data", default=None, help="dataset root in PCN layout (default: the embedded set)"
    )
    p.add_argument(
        "--baseline-steps",
        type=registry.loop.positive_int,
        default=None,
        help="ED steps for the baseline decoders (default: the preset's)",
    )
    flags.add_matmul_dtype(p)
    p.add_argument("--jobs", default=None, help="comma-separated jobs or prefixes (default: all)")
    p.add_argument("--list", action="store_true", help="print each job's state and exit")
    args = p.parse_args(argv)
    select(jobs(registry.runs_from(args)), args.jobs)  # a bad --jobs fails before any work
    return args


def main(argv=None) -> None:
    result = registry.cli(run, build_args, argv)
    if isinstance(result, dict) and result.get("left"):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
