"""One call on a GPU machine: set up, build the data, check the GPU against the CPU, time the
paper preset's steps and train it, all within a time budget, always writing what it has.

    python -m benchmarks.device_run [--budget 480] [--dry-run] [--out DIR] [--commit REV]
    python -m benchmarks.device_run --make-wheelhouse          (what `make wheelhouse` runs)

Stages, in order (docs/gpu.md says what each records and how to read it):

1. setup: the GPU and its driver (nvidia-smi), this Python's `pip list`, and the wheels of
   `wheelhouse/` that this Python lacks, installed with `pip install --no-index --no-deps`
   into a scratch folder that goes on the worker's path.
2. correctness: from the same parameters and batch, one ED train step (eq. 1) and one GAN step
   of the preset on the accelerator and on `jax.devices("cpu")`, compared at true float32
   matmuls (`TOL`) and at the default precision (TF32 on recent NVIDIA GPUs, `TOL_DEFAULT`);
   the chamfer's brute-force search against scipy's cKDTree on a 16384-point pair.
3. speed: float32 / bfloat16 / TF32 matmul peaks, then samples/s and MFU of the ED train step
   at the preset's batch (24) and at the largest batch that fits, in float32 and with
   bfloat16 matmuls (`ModelConfig.matmul_dtype`, where the config has it); the latency of one
   completion (16384 points) and the certified EMD of a 16384-point pair.
4. data: the embedded base benchmark (`python -m dpcgjax.data build`, all cores), or as many
   models per category as the stage's time allows.
5. train: the preset's encoder-decoder on that data for the rest of the budget (from
   `dpcgjax/weights/<preset>.npz` where one is shipped, else from scratch); its float16
   weights, metrics.jsonl, learning curves and a figure of test-split completions.

This process imports no JAX: stages 2-5 run in a worker process that it watches. A stage that
crashes the worker, or runs past its deadline (then the worker is killed), loses only what it
had not written yet; a new worker goes on with the stages left. After every stage,
`$OUT/device/summary.json` and `$OUT/device/table.md` are written again (`$OUT` defaults to
`runs/`). Every stage's deadline comes from the budget (`plan.SHARE`, `plan.KEEP`).

`--dry-run` runs every stage on the `tiny` preset on the CPU (both sides of the correctness
check then run on the CPU: it tests the plumbing, not a GPU), in about a minute of CPU time.

This file parses the arguments and watches the worker; the stages are modules of
`benchmarks/device/` (`setup`, `checks` for correctness, `speed`, `data`, `train`), run by
`worker` and summed up by `report`.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

from benchmarks.device.checks import (
    TOL,
    check_chamfer,
    check_ed_step,
    on_device,
    rel,
    step_verdict,
    tree_rel_error,
    worst_leaf,
)
from benchmarks.device.commands import run_cmd
from benchmarks.device.plan import (
    DEFAULT_BUDGET_S,
    DRY_BUDGET_S,
    END_S,
    FAULT_ENV,
    FINAL,
    GRACE_S,
    KEEP,
    REPO,
    STAGES,
    error_text,
    now_s,
    read_json,
    stage_deadline,
    write_json,
)
from benchmarks.device.report import collect, fmt, format_table
from benchmarks.device.setup import WHEELS, install_wheels, make_wheelhouse, setup_stage
from benchmarks.device.speed import certified_emd, fit_batch, mixed_config
from benchmarks.device.worker import worker

# This module's interface: the entry point, and the stages' names that tests reach through it.
__all__ = [
    "DRY_BUDGET_S",
    "FAULT_ENV",
    "GRACE_S",
    "STAGES",
    "TOL",
    "Watcher",
    "certified_emd",
    "check_chamfer",
    "check_ed_step",
    "collect",
    "fit_batch",
    "format_table",
    "install_wheels",
    "main",
    "mixed_config",
    "now_s",
    "on_device",
    "rel",
    "stage_deadline",
    "step_verdict",
    "tree_rel_error",
    "worst_leaf",
    "write_json",
]


# ============================================================================= the watcher


class Watcher:
    """Starts workers for the stages left, kills one whose stage overruns, and writes the
    summary whenever a stage's record changes."""

    def __init__(self, plan: dict, log: pathlib.Path):
        self.plan, self.log = plan, log
        self.work, self.out = pathlib.Path(plan["work"]), pathlib.Path(plan["out"])
        self.parts = self.work / "parts"
        self.proc: subprocess.Popen | None = None
        self.seen: dict[str, float] = {}

    def env(self) -> dict:
        env = dict(os.environ, PYTHONUNBUFFERED="1", TQDM_MININTERVAL="5")
        path = [self.plan["site"], str(REPO), env.get("PYTHONPATH", "")]
        env["PYTHONPATH"] = os.pathsep.join(p for p in path if p)
        if self.plan["dry_run"]:
            env.setdefault("JAX_PLATFORMS", "cpu")
            env.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")  # fast CPU compiles
        return env

    def changed(self) -> bool:
        stamps = {p.name: p.stat().st_mtime for p in self.parts.glob("*.json")}
        if stamps == self.seen:
            return False
        self.seen = stamps
        return True

    def kill(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        for sig, wait in ((signal.SIGTERM, 3), (signal.SIGKILL, 5)):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, sig)
            try:
                self.proc.wait(wait)
                return
            except subprocess.TimeoutExpired:
                continue

    def run_worker(self) -> tuple[int | None, str | None]:
        """One worker until it exits or is killed: (exit status, the stage it was killed in)."""
        plan_path = self.work / "plan.json"
        write_json(plan_path, self.plan)
        with contextlib.suppress(FileNotFoundError):
            (self.work / "progress.json").unlink()
        with open(self.log, "a") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "benchmarks.device_run", "--worker", str(plan_path)],
                stdout=log,
                stderr=subprocess.STDOUT,
                env=self.env(),
                cwd=REPO,
                start_new_session=True,
            )
            while self.proc.poll() is None:
                time.sleep(0.5)
                if self.changed():
                    self.write_summary()
                prog = read_json(self.work / "progress.json") or {}
                late = prog and now_s() > prog["deadline"] + GRACE_S
                if late or now_s() > self.plan["deadline"] + GRACE_S:
                    self.kill()
                    return None, prog.get("stage")
        return self.proc.returncode, None

    def run(self) -> None:
        while True:
            left = [s for s in self.plan["stages"] if s != "setup" and not self.final(s)]
            if not left:
                break
            keep = KEEP["dry" if self.plan["dry_run"] else "gpu"][left[0]]
            if now_s() + keep * self.plan["budget_s"] > self.plan["deadline"]:
                for s in left:
                    self.mark(s, "not run", "out of time before it could start")
                break
            code, killed = self.run_worker()
            prog = read_json(self.work / "progress.json") or {}
            stage = killed or prog.get("stage") or left[0]
            if not self.final(stage):  # the stage the worker was in, or the first if none
                if killed:
                    self.mark(stage, "timed out", "killed with its worker past its deadline")
                else:
                    self.mark(stage, "crashed", f"its worker exited with status {code}")
        self.write_summary()

    def final(self, stage: str) -> bool:
        return (read_json(self.parts / f"{stage}.json") or {}).get("status") in FINAL

    def mark(self, stage: str, status: str, why: str) -> None:
        rec = read_json(self.parts / f"{stage}.json") or {}
        rec["status"] = status
        rec.setdefault("errors", []).append(f"{why} (log: {self.log.name})")
        write_json(self.parts / f"{stage}.json", rec)

    def write_summary(self) -> dict:
        summary = collect(self.plan, self.parts)
        dest = self.out
        write_json(dest / "summary.json", summary)
        (dest / "table.md").write_text(format_table(summary))
        return summary


# ============================================================================= main


def git_commit() -> str:
    rc, out = run_cmd(["git", "rev-parse", "--short=12", "HEAD"], 20, cwd=REPO)
    return out if rc == 0 else "unknown (no git here: pass --commit)"


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.device_run", description=__doc__.splitlines()[0]
    )
    p.add_argument("--budget", type=float, default=None,
                   help=f"seconds for everything (default {DEFAULT_BUDGET_S:g}; "
                   f"{DRY_BUDGET_S:g} with --dry-run)")  # fmt: skip
    p.add_argument("--dry-run", action="store_true", help="every stage on the tiny preset, CPU")
    p.add_argument("--out", default=None, help="results folder (default $OUT, else runs/)")
    p.add_argument("--work", default=None, help="scratch folder (default runs/device-work)")
    p.add_argument("--wheelhouse", default=str(REPO / "wheelhouse"))
    p.add_argument("--commit", default=os.environ.get("DEVICE_RUN_COMMIT"))
    p.add_argument("--stages", default=",".join(STAGES), help="a comma-separated subset")
    p.add_argument("--make-wheelhouse", action="store_true", help="fill --wheelhouse and stop")
    p.add_argument("--wheels", default=",".join(WHEELS), help="with --make-wheelhouse")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.budget is not None and args.budget <= 0:
        p.error(f"--budget must be > 0 seconds, got {args.budget:g}")
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    bad = [s for s in stages if s not in STAGES]
    if bad or not stages:
        p.error(f"--stages: unknown {bad or args.stages!r}; choose from {','.join(STAGES)}")
    args.stages = [s for s in STAGES if s in stages]
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.worker:
        worker(pathlib.Path(args.worker))
        return 0
    if args.make_wheelhouse:
        return make_wheelhouse(pathlib.Path(args.wheelhouse), args.wheels.split(","))
    t0 = now_s()
    budget = args.budget or (DRY_BUDGET_S if args.dry_run else DEFAULT_BUDGET_S)
    out = pathlib.Path(args.out or os.environ.get("OUT") or REPO / "runs").absolute()
    work = pathlib.Path(args.work or REPO / "runs" / "device-work").absolute()
    if work == out / "device" or out / "device" in work.parents:
        print(f"device_run: error: --work must lie outside {out / 'device'} (it all comes back)")
        return 2
    if (work / "parts").exists():
        shutil.rmtree(work / "parts")  # a fresh run; the data and compile cache stay
    (out / "device").mkdir(parents=True, exist_ok=True)
    plan = {
        "t0": t0,
        "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "deadline": t0 + budget - END_S,
        "budget_s": budget,
        "dry_run": args.dry_run,
        "stages": args.stages,
        "out": str(out / "device"),
        "work": str(work),
        "site": str(work / "site"),
        "wheelhouse": str(pathlib.Path(args.wheelhouse).absolute()),
        "commit": args.commit or git_commit(),
    }
    log = out / "device" / "log.txt"
    log.write_text("")
    watcher = Watcher(plan, log)

    def stop(signum, frame):
        watcher.kill()
        watcher.write_summary()
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, stop)
    parts = work / "parts"
    if "setup" in plan["stages"]:
        try:
            rec = setup_stage(plan, parts)
        except Exception as e:
            rec = {"status": "failed", "errors": [error_text(e)]}
            write_json(parts / "setup.json", rec)
        say(f"setup: {rec['status']}, {len(rec.get('gpus') or [])} GPU(s)")
    watcher.write_summary()
    watcher.run()
    summary = watcher.write_summary()
    for name, rec in summary["stages"].items():
        say(f"{name}: {rec.get('status')} ({fmt(rec.get('wall_s'), '.0f')} s)")
    print(format_table(summary))
    print(f"wrote {out / 'device'} in {now_s() - t0:.0f} s")
    return 0


def say(msg: str) -> None:
    print(f"[device-run] {msg}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
