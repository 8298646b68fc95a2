"""The run's plan: its stages, their shares of the budget, what each measures, and each stage's
record and deadline."""

from __future__ import annotations

import json
import os
import pathlib
import time
import traceback
from collections.abc import Callable

REPO = pathlib.Path(__file__).resolve().parents[2]
WORKER_STAGES = ("correctness", "speed", "data", "train")
STAGES = ("setup", *WORKER_STAGES)
# Fractions of the budget, on a GPU and in the dry run: the most a stage may take, and what is
# kept back for each stage still to come (a stage ends early rather than eat a later one's).
SHARE = {
    "gpu": {"correctness": 0.20, "speed": 0.30, "data": 0.12, "train": 1.0},
    "dry": {"correctness": 0.22, "speed": 0.22, "data": 0.20, "train": 1.0},
}
KEEP = {
    "gpu": {"correctness": 0.04, "speed": 0.06, "data": 0.04, "train": 0.15},
    "dry": {"correctness": 0.05, "speed": 0.05, "data": 0.10, "train": 0.25},
}
GRACE_S = 10.0  # a stage still running this long after its deadline is killed with its worker
END_S = 4.0  # kept back at the very end to write the summary and the log
DEFAULT_BUDGET_S = 480.0
# A cap, not a target: the dry run ends when its work is done (about a minute of CPU time),
# and a busy machine still gets the time that work needs.
DRY_BUDGET_S = 300.0
FINAL = ("ok", "failed", "skipped", "crashed", "timed out", "not run")
FAULT_ENV = "DEVICE_RUN_FAULT"  # "<stage>:hang" or "<stage>:crash": how the tests break a worker

# Where the frames that `error_text` names lie: this package and its entry point.
PACKAGE_DIR = os.path.dirname(__file__)
ENTRY_FILE = os.path.join(os.path.dirname(PACKAGE_DIR), "device_run.py")


def settings(dry_run: bool) -> dict:
    """What each stage measures: the paper preset on a GPU, or the tiny one on a CPU.

    The dry run compiles each code path once: on a CPU the default matmul precision is true
    float32 (no second comparison), and the other variants run through the same functions."""
    if dry_run:
        return dict(
            preset="tiny",
            precisions=("highest",),
            variants=("float32",),
            largest_for=("float32",),
            infer_with_g=(False,),
            check_batch=2,
            chamfer_points=2048,
            peak_sizes=(512,),
            max_batch_cap=16,
            timed_steps=3,
            infer_reps=2,
            emd_points=None,  # its compile alone is ~10 s of a CPU; tests/losses cover it
            data=dict(per_category=3, categories=("airplane", "car"), workers=1),
            n_val=2,
            n_test=2,
            eval_points=128,
            compare_shipped=None,
        )
    return dict(
        preset="paper",
        precisions=("highest", None),  # None: the default precision (TF32 on NVIDIA GPUs)
        variants=("float32", "bfloat16"),
        largest_for=("float32", "bfloat16"),
        infer_with_g=(False, True),
        check_batch=2,
        chamfer_points=16384,
        peak_sizes=(4096, 8192),
        max_batch_cap=1024,
        timed_steps=10,
        infer_reps=7,
        emd_points=16384,
        data=dict(per_category=200, categories=None, workers=16),
        n_val=32,
        n_test=16,
        eval_points=1024,
        compare_shipped="cpu-long",
    )


def presets(s: dict):
    from dpcgjax import config as C

    return C.preset(s["preset"])


def now_s() -> float:
    return time.time()


def cpu_s() -> float:
    """CPU seconds of this process and of its finished children (user + system)."""
    import resource

    use = [resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    return sum(u.ru_utime + u.ru_stime for u in use)


def write_json(path: pathlib.Path, obj) -> None:
    """Atomic: a reader never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=str))
    os.replace(tmp, path)


def read_json(path: pathlib.Path, default=None):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return default


def own_file(filename: str) -> bool:
    return os.path.dirname(filename) == PACKAGE_DIR or filename == ENTRY_FILE


def error_text(e: BaseException) -> str:
    """One line: the exception and where in the device run's own files it was raised."""
    frames = [f for f in traceback.extract_tb(e.__traceback__) if own_file(f.filename)]
    where = f" (line {frames[-1].lineno}, {frames[-1].name})" if frames else ""
    msg = str(e).strip().splitlines()[0][:300] if str(e).strip() else ""
    return f"{type(e).__name__}: {msg}{where}"


class Stage:
    """A stage's record, its deadline and the file it is saved to after every measurement."""

    def __init__(self, name: str, plan: dict, parts: pathlib.Path):
        self.name, self.plan, self.path = name, plan, parts / f"{name}.json"
        self.start, self.cpu0 = now_s(), cpu_s()
        self.deadline = stage_deadline(plan, name, self.start)
        self.rec = read_json(self.path) or {}  # what an earlier, killed worker wrote
        self.rec.update(status="running", started=self.start, deadline=self.deadline)
        self.rec.setdefault("errors", [])
        self.rec.setdefault("skipped", [])

    def left(self) -> float:
        return self.deadline - now_s()

    def save(self) -> None:
        self.rec["wall_s"] = round(now_s() - self.start, 2)
        self.rec["cpu_s"] = round(cpu_s() - self.cpu0, 1)
        write_json(self.path, self.rec)

    def afford(self, what: str, need_s: float) -> bool:
        """Whether `need_s` seconds are left for `what`; if not, say so in the record."""
        if self.left() >= need_s:
            return True
        self.rec["skipped"].append(
            f"{what}: {max(self.left(), 0):.0f} s left of the stage, needs about {need_s:.0f} s"
        )
        self.save()
        return False

    def attempt(self, what: str, fn: Callable[[], object]):
        """fn(), or None with its error recorded: one measurement never ends the stage."""
        try:
            return fn()
        except Exception as e:
            self.rec["errors"].append(f"{what}: {error_text(e)}")
            self.save()
            return None


def stage_deadline(plan: dict, name: str, start: float) -> float:
    """start + the stage's share, but never into what the stages after it keep back."""
    mode = "dry" if plan["dry_run"] else "gpu"
    later = plan["stages"][plan["stages"].index(name) + 1 :]
    keep = sum(KEEP[mode][s] for s in later) * plan["budget_s"]
    return min(start + SHARE[mode][name] * plan["budget_s"], plan["deadline"] - keep)
