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
`runs/`). Every stage's deadline comes from the budget (`SHARE`, `KEEP`).

`--dry-run` runs every stage on the `tiny` preset on the CPU (both sides of the correctness
check then run on the CPU: it tests the plumbing, not a GPU), in about a minute of CPU time.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import gc
import importlib.metadata
import json
import os
import pathlib
import re
import shutil
import signal
import statistics
import subprocess
import sys
import time
import traceback
import zipfile
from collections.abc import Callable

REPO = pathlib.Path(__file__).resolve().parents[1]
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
# What `make wheelhouse` fetches: what the GPU image lacks (its packages: docs/gpu.md). None:
# a wheel for any Python; a version: the binary wheel for that CPython (the image's python3).
WHEELS = {"trimesh": None, "rtree": None, "embreex": "3.12"}
MANYLINUX = ("manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_17_x86_64")
TRAVEL_LIMIT_MIB = 64.0  # what the device tool carries: tracked + untracked files + carried paths
# Accelerator against CPU at true float32 matmuls ("highest"): the pass bars. Relative
# differences; grads are compared through Adam's first moment after the step (0.1 x grad).
TOL = {"loss_rel": 1e-4, "grad_rel": 1e-3, "chamfer_rel": 1e-5, "tie_abs": 1e-6}
# At the default matmul precision (TF32 inputs on NVIDIA GPUs since Ampere): reported beside.
TOL_DEFAULT = {"loss_rel": 1e-2, "grad_rel": 5e-2}
FINAL = ("ok", "failed", "skipped", "crashed", "timed out", "not run")
# Where each module named on the command line imports from (a wheel's module = its name).
IMPORT_PROBE = (
    "import importlib, sys\nfor m in sys.argv[1:]: print(m, importlib.import_module(m).__file__)"
)
FAULT_ENV = "DEVICE_RUN_FAULT"  # "<stage>:hang" or "<stage>:crash": how the tests break a worker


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


# ============================================================================= records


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


def error_text(e: BaseException) -> str:
    """One line: the exception and where in this file it was raised."""
    frames = [f for f in traceback.extract_tb(e.__traceback__) if f.filename == __file__]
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


# ============================================================================= set-up


def run_cmd(cmd: list[str], timeout: float, **kw) -> tuple[int, str]:
    """(exit status, output) of a command in a process group of its own, all of which is
    killed past `timeout` (then 124); 127 when the command is missing."""
    try:
        proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            start_new_session=True, **kw,
        )  # fmt: skip
    except FileNotFoundError:
        return 127, f"{cmd[0]}: not found"
    CHILDREN.add(proc.pid)
    try:
        out, _ = proc.communicate(timeout=max(timeout, 1))
    except subprocess.TimeoutExpired:
        end_group(proc.pid)
        out, _ = proc.communicate()
        return 124, f"{' '.join(cmd[:4])}: timed out after {timeout:.0f} s\n{out[-300:]}"
    finally:
        CHILDREN.discard(proc.pid)
    return proc.returncode, out.strip()


CHILDREN: set[int] = set()  # the process groups of the commands running now


def end_group(pid: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, signal.SIGKILL)


def end_children_and_exit(signum, frame) -> None:
    """A worker told to stop (SIGTERM) ends its commands' process groups first."""
    for pid in list(CHILDREN):
        end_group(pid)
    os._exit(128 + signum)


def gpu_info() -> dict:
    """nvidia-smi's name, driver, memory and clocks of each GPU (or why there are none)."""
    fields = "name,driver_version,memory.total,clocks.max.sm,clocks.max.mem,power.limit"
    rc, out = run_cmd(["nvidia-smi", f"--query-gpu={fields}", "--format=csv,noheader,nounits"], 30)
    if rc != 0:
        return {"gpus": [], "nvidia_smi": out[-300:]}
    keys = ["name", "driver", "memory_mib", "max_sm_mhz", "max_mem_mhz", "power_limit_w"]
    gpus = [dict(zip(keys, (v.strip() for v in line.split(",")))) for line in out.splitlines()]
    rc, cuda = run_cmd(["nvidia-smi"], 30)
    found = re.search(r"CUDA Version:\s*([\d.]+)", cuda)
    return {"gpus": gpus, "driver_cuda": found.group(1) if found else None}


def wheel_fits(path: pathlib.Path) -> tuple[str, bool]:
    """(the distribution a wheel holds, as pip normalises it; whether this Python can install
    it, by its tags)."""
    try:
        from packaging.tags import sys_tags
        from packaging.utils import parse_wheel_filename
    except ImportError:  # no `packaging`: pip decides
        return re.sub(r"[-_.]+", "-", path.name.split("-")[0]).lower(), True
    name, _, _, tags = parse_wheel_filename(path.name)
    return str(name), not tags.isdisjoint(set(sys_tags()))


def installed_version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def install_wheels(wheelhouse: pathlib.Path, site: pathlib.Path, everything: bool) -> dict:
    """Installs the wheelhouse's packages that this Python lacks (all that fit it with
    `everything`, as the dry run does) into `site` with one `pip install --no-index --no-deps`,
    then checks in a fresh process that each one imports from there."""
    wheels = sorted(wheelhouse.glob("*.whl")) if wheelhouse.is_dir() else []
    if not wheels:
        return {
            "status": "skipped",
            "reason": f"no wheels in {wheelhouse} (`make wheelhouse` fills it)",
        }
    rec = {"wheelhouse": str(wheelhouse), "site": str(site), "packages": {}}
    todo = []
    for wheel in wheels:
        name, fits = wheel_fits(wheel)
        have = installed_version(name)
        entry = {"wheel": wheel.name, "present": have}
        if have and not everything:
            entry["action"] = "kept the installed one"
        elif not fits:
            entry["action"] = "no wheel for this Python" + ("" if have else " (missing)")
        else:
            todo.append(wheel)
            entry["action"] = "to install"
        rec["packages"][name] = entry
    if todo:
        site.mkdir(parents=True, exist_ok=True)
        rc, out = run_cmd(
            [sys.executable, "-m", "pip", "install", "--no-index", "--no-deps", "--no-compile",
             "--no-cache-dir", "--disable-pip-version-check", "--upgrade", "--target", str(site),
             *map(str, todo)],
            300,
        )  # fmt: skip
        if rc != 0:
            rec["pip"] = out[-600:]
        if rc != 0 and "No module named pip" in out:  # a wheel is a zip of site-packages
            rec["pip"] += "\nno pip: unzipped the wheels instead"
            for wheel in todo:
                with zipfile.ZipFile(wheel) as z:
                    z.extractall(site)
        names = [wheel_fits(w)[0] for w in todo]
        mods = [n.replace("-", "_") for n in names]  # the module of each (WHEELS: its name)
        path = os.pathsep.join(p for p in (str(site), os.environ.get("PYTHONPATH")) if p)
        _, found = run_cmd(
            [sys.executable, "-c", IMPORT_PROBE, *mods], 60, env=dict(os.environ, PYTHONPATH=path)
        )
        where = dict(line.split(" ", 1) for line in found.splitlines() if " " in line)
        for name, mod in zip(names, mods):
            ok = str(where.get(mod, "")).startswith(str(site))
            rec["packages"][name].update(
                action="installed" if ok else "failed", imports_from=where.get(mod)
            )
    failed = [
        n
        for n, e in rec["packages"].items()
        if e["action"] == "failed" or "(missing)" in e["action"]
    ]
    rec["status"] = "failed" if failed else "ok"
    return rec


def pip_list() -> list[str] | str:
    rc, out = run_cmd(
        [sys.executable, "-m", "pip", "list", "--format=freeze", "--disable-pip-version-check"], 60
    )
    return out.splitlines() if rc == 0 else out[-300:]


def setup_stage(plan: dict, parts: pathlib.Path) -> dict:
    t0 = now_s()
    rec = {"status": "running", "started": t0}
    rec.update(gpu_info())
    rec["python"] = sys.version.split()[0]
    rec["executable"] = sys.executable
    rec["cpu_count"] = os.cpu_count()
    rec["install"] = install_wheels(
        pathlib.Path(plan["wheelhouse"]), pathlib.Path(plan["site"]), plan["dry_run"]
    )
    rec["pip_list"] = pip_list()
    rec["status"] = "failed" if rec["install"].get("status") == "failed" else "ok"
    rec["wall_s"] = round(now_s() - t0, 2)
    write_json(parts / "setup.json", rec)
    return rec


# ============================================================================= worker: helpers


def tree_rel_error(a, b) -> float:
    """||a - b|| / ||b|| over every leaf of two pytrees (float64); inf where b is 0 and a not."""
    import jax
    import numpy as np

    la = [np.asarray(x, np.float64) for x in jax.tree.leaves(a)]
    lb = [np.asarray(x, np.float64) for x in jax.tree.leaves(b)]
    num = float(np.sqrt(sum(((x - y) ** 2).sum() for x, y in zip(la, lb))))
    den = float(np.sqrt(sum((y**2).sum() for y in lb)))
    if not np.isfinite(num):
        return float("inf")
    return num / den if den > 0 else (0.0 if num == 0 else float("inf"))


def worst_leaf(a, b) -> tuple[str, float]:
    """The leaf of two pytrees with the largest relative difference, and that difference."""
    import jax

    pa = jax.tree_util.tree_flatten_with_path(a)[0]
    pb = jax.tree.leaves(b)
    worst = ("", 0.0)
    for (path, x), y in zip(pa, pb):
        r = tree_rel_error(x, y)
        if r > worst[1] or r != r:
            worst = (jax.tree_util.keystr(path), r)
    return worst


def rel(a: float, b: float) -> float:
    a, b = float(a), float(b)
    if a != a or b != b:
        return float("inf")
    return abs(a - b) / max(abs(b), 1e-30)


def adam_mu(opt_state):
    """Adam's first moment, (1 - b1) x the gradient after one step."""
    import jax

    for s in jax.tree.leaves(opt_state, is_leaf=lambda x: hasattr(x, "mu")):
        if hasattr(s, "mu"):
            return s.mu
    raise ValueError("no Adam state (mu) in the optimiser state")


def precision_ctx(precision: str | None):
    import jax

    return (
        contextlib.nullcontext() if precision is None else jax.default_matmul_precision(precision)
    )


def compare_metrics(dev: dict, ref: dict, keys) -> dict:
    return {
        k: {"device": float(dev[k]), "reference": float(ref[k]), "rel": rel(dev[k], ref[k])}
        for k in keys
        if k in dev and k in ref
    }


def on_device(step, state, batch, device, precision):
    """One call of a jitted step on `device` from copies of state and batch: (state, metrics,
    seconds), all fetched to the host."""
    import jax

    t0 = time.perf_counter()
    with precision_ctx(precision):
        new, metrics = step(jax.device_put(state, device), jax.device_put(batch, device))
        out = jax.device_get((new, metrics))
    return (*out, time.perf_counter() - t0)


def step_verdict(rec: dict, loss_keys, tol: dict) -> bool:
    ok = all(rec["metrics"][k]["rel"] <= tol["loss_rel"] for k in loss_keys if k in rec["metrics"])
    return bool(ok and rec["grad_rel_l2"] <= tol["grad_rel"])


def check_ed_step(cfg, device, ref_device, precision, reference=None) -> tuple[dict, tuple]:
    """The ED train step from one state and batch on `device` and `ref_device`.

    Returns (record, the reference's outputs, to reuse for another precision)."""
    import jax

    from benchmarks.bench_train import make_batch
    from dpcgjax.train.ed import create_train_state, make_train_step

    batch = make_batch(cfg.batch_size, cfg.data.n_input, cfg.n_gt or 16384, seed=4)
    state = jax.device_get(create_train_state(cfg, jax.random.key(0)))
    step = make_train_step(cfg, knn_backend="brute")  # the accelerator's search, on both sides
    new, m, secs = on_device(step, state, batch, device, precision)
    if reference is None:
        reference = on_device(step, state, batch, ref_device, "highest")
    ref_new, ref_m, ref_secs = reference
    rec = {
        "precision": precision or "default",
        "batch": cfg.batch_size,
        "metrics": compare_metrics(m, ref_m, ("loss", "emd_coarse", "cd_dense", "grad_norm")),
        "grad_rel_l2": tree_rel_error(adam_mu(new.opt_state), adam_mu(ref_new.opt_state)),
        "grad_worst_leaf": worst_leaf(adam_mu(new.opt_state), adam_mu(ref_new.opt_state)),
        "update_rel_l2": tree_rel_error(
            jax.tree.map(lambda a, b: a - b, new.params, state.params),
            jax.tree.map(lambda a, b: a - b, ref_new.params, state.params),
        ),
        "seconds": {"device": round(secs, 2), "reference": round(ref_secs, 2)},
    }
    return rec, reference


def check_gan_step(ed_cfg, gan_cfg, device, ref_device, precision, reference=None):
    """The GAN step (d_steps D updates, one G update) on both devices, as `check_ed_step`."""
    import jax
    import numpy as np

    from dpcgjax.train.gan import create_gan_state, make_gan_step

    dim = ed_cfg.model.gfv_dim
    rng = np.random.default_rng(6)
    shape = (gan_cfg.d_steps, gan_cfg.batch_size, dim)
    x = np.abs(rng.normal(size=shape)).astype(np.float32)  # GFVs are max-pooled ReLUs: >= 0
    batch = {"x": x, "y": (x + 0.3 * np.abs(rng.normal(size=shape))).astype(np.float32)}
    state = jax.device_get(create_gan_state(gan_cfg, dim, jax.random.key(1)))
    step = make_gan_step(gan_cfg)
    new, m, secs = on_device(step, state, batch, device, precision)
    if reference is None:
        reference = on_device(step, state, batch, ref_device, "highest")
    ref_new, ref_m, ref_secs = reference
    keys = ("loss_d", "loss_g", "g_adv", "g_feat", "l1_gx_y", "d_prob_real", "d_prob_fake")
    rec = {
        "precision": precision or "default",
        "batch": list(shape),
        "metrics": compare_metrics(m, ref_m, keys),
        "grad_rel_l2": tree_rel_error(adam_mu(new.g.opt_state), adam_mu(ref_new.g.opt_state)),
        "grad_worst_leaf": worst_leaf(adam_mu(new.g.opt_state), adam_mu(ref_new.g.opt_state)),
        "d_params_rel_l2": tree_rel_error(new.d.params, ref_new.d.params),
        "seconds": {"device": round(secs, 2), "reference": round(ref_secs, 2)},
    }
    return rec, reference


def check_chamfer(n: int) -> dict:
    """The chamfer's brute-force search on the default device against scipy's cKDTree.

    Each chosen neighbour must be a nearest one (its float64 distance within `TOL["tie_abs"]`
    of cKDTree's, so float32 near-ties pass) and the paper's CD (eq. 8) within
    `TOL["chamfer_rel"]` of cKDTree's, computed in float64."""
    import numpy as np
    from scipy.spatial import cKDTree

    from dpcgjax.losses.chamfer import nearest_sq_dists

    rng = np.random.default_rng(7)
    x = rng.uniform(-0.5, 0.5, (1, n, 3)).astype(np.float32)
    v = rng.normal(size=(n, 3))
    y = (0.45 * v / np.linalg.norm(v, axis=1, keepdims=True))[None].astype(np.float32)
    t0 = time.perf_counter()
    # chamfer(backend="brute")'s distances: the brute-force neighbours, recomputed exactly
    got_xy, got_yx = (
        np.sqrt(np.asarray(d, np.float64)[0]) for d in nearest_sq_dists(x, y, backend="brute")
    )
    value = float(got_xy.mean() + got_yx.mean())  # eq. 8
    t_dev = time.perf_counter() - t0
    t0 = time.perf_counter()
    x64, y64 = x[0].astype(np.float64), y[0].astype(np.float64)
    d_xy, _ = cKDTree(y64).query(x64)
    d_yx, _ = cKDTree(x64).query(y64)
    t_ref = time.perf_counter() - t0
    excess = float(np.abs(np.concatenate([got_xy - d_xy, got_yx - d_yx])).max())
    ref_value = float(d_xy.mean() + d_yx.mean())
    r = rel(value, ref_value)
    return {
        "points": n,
        "value": value,
        "reference": ref_value,
        "rel": r,
        "max_excess_distance": excess,
        "passed": bool(r <= TOL["chamfer_rel"] and excess <= TOL["tie_abs"]),
        "seconds": {"device": round(t_dev, 2), "reference": round(t_ref, 2)},
    }


# ============================================================================= worker: stages


def presets(s: dict):
    from dpcgjax import config as C

    return C.preset(s["preset"])


def correctness(st: Stage, s: dict) -> None:
    import jax

    ed_cfg, gan_cfg = presets(s)
    ed_cfg = dataclasses.replace(ed_cfg, batch_size=s["check_batch"])
    device, ref_device = jax.devices()[0], jax.devices("cpu")[0]
    st.rec.update(device=str(device), reference=str(ref_device), tolerance=TOL)
    st.rec["tolerance_default"] = TOL_DEFAULT
    if device.platform == "cpu":
        st.rec["note"] = "both sides on the CPU: this checks the plumbing, not an accelerator"
    st.rec.setdefault("ed", {})
    st.rec.setdefault("gan", {})
    refs, need = {}, 10.0  # a pass at another precision costs about what the first one did
    for precision in s["precisions"]:
        label, tol = precision or "default", TOL if precision == "highest" else TOL_DEFAULT
        if label in st.rec["ed"] or not st.afford(f"the steps at {label} precision", need):
            continue
        t_pass = time.perf_counter()

        def ed(precision=precision):
            return check_ed_step(ed_cfg, device, ref_device, precision, refs.get("ed"))

        out = st.attempt(f"ED step ({label})", ed)
        if out:
            rec, refs["ed"] = out
            rec["passed"] = step_verdict(rec, ("loss", "emd_coarse", "cd_dense"), tol)
            st.rec["ed"][label] = rec
            st.save()

        def gan(precision=precision):
            return check_gan_step(ed_cfg, gan_cfg, device, ref_device, precision, refs.get("gan"))

        out = st.attempt(f"GAN step ({label})", gan)
        if out:
            rec, refs["gan"] = out
            rec["passed"] = step_verdict(rec, ("loss_d", "loss_g"), tol)
            st.rec["gan"][label] = rec
            st.save()
        need = 1.2 * (time.perf_counter() - t_pass)
        if precision == "highest" and "chamfer" not in st.rec:
            ch = st.attempt("chamfer", lambda: check_chamfer(s["chamfer_points"]))
            if ch:
                st.rec["chamfer"] = ch
                st.save()
    checks = [st.rec["ed"].get("highest"), st.rec["gan"].get("highest"), st.rec.get("chamfer")]
    st.rec["passed"] = all(c is not None and c["passed"] for c in checks)
    st.rec["status"] = "ok" if st.rec["passed"] else "failed"


def mixed_config(cfg):
    """The config with bfloat16 matmuls, or None where ModelConfig has no `matmul_dtype`."""
    if getattr(cfg.model, "matmul_dtype", None) is None:
        return None
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, matmul_dtype="bfloat16"))


def tree_bytes(tree) -> int:
    import jax

    return int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree)))


def memory_record(compiled) -> dict | None:
    ma = compiled.memory_analysis()
    if ma is None:
        return None
    names = ("argument", "output", "alias", "temp", "generated_code")
    return {n: int(getattr(ma, f"{n}_size_in_bytes", 0)) for n in names}


def device_limit() -> int | None:
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("bytes_limit")


def fit_batch(mem: dict | None, state_bytes: int, batch: int, limit: int | None, cap: int):
    """The largest batch (a multiple of 8) whose step should fit in 85 % of `limit`, from the
    compiled step's memory at `batch`: the state is fixed, the rest grows with the batch."""
    if mem is None or limit is None:
        return 2 * batch, "no device memory limit known (CPU): twice the batch"
    total = mem["argument"] + mem["output"] - mem["alias"] + mem["temp"]
    fixed = state_bytes * (1 if mem["alias"] else 2)  # a donated state is updated in place
    per_sample = max(total - fixed, 1) / batch
    fit = int((0.85 * limit - fixed) / per_sample) // 8 * 8
    note = f"{per_sample / 2**20:.1f} MiB a sample, limit {limit / 2**30:.1f} GiB"
    return max(min(fit, cap), batch), note


def time_step(st: Stage, s: dict, label: str, cfg, batch: int, peaks: dict, max_s=60.0) -> dict:
    """Compile the ED step at `batch`, time it (steps until the count, `max_s` of steps or the
    deadline), and return its record with MFU against its own precision's matmul peak and
    against the bf16 peak."""
    from benchmarks.bench_train import JaxStep, make_batch, step_record

    cfg = dataclasses.replace(cfg, batch_size=batch)
    step = JaxStep(cfg, make_batch(batch, cfg.data.n_input, cfg.n_gt or 16384, seed=8))
    times = []
    t_end = st.deadline - 2
    while len(times) < s["timed_steps"] and (
        not times or (time.time() + times[-1] < t_end and sum(times) < max_s)
    ):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    peak_name = "bfloat16" if label == "bfloat16" else "float32"
    peak = peaks.get(peak_name) or peaks.get("float32") or float("nan")
    rec = step_record(s["preset"], step, times, peak)
    rec.update(precision=label, peak_name=peak_name, memory=memory_record(step.compiled))
    rec["state_bytes"] = tree_bytes(step.state)
    if peaks.get("bfloat16"):
        rec["mfu_model_vs_bf16_peak"] = rec["flops_model"] / rec["step_s"] / peaks["bfloat16"]
    del rec["times_s"]
    rec["step_ms"] = [round(1e3 * t, 3) for t in times]
    del step
    gc.collect()
    return rec


def is_oom(e: BaseException) -> bool:
    text = str(e).lower()
    return "resource_exhausted" in text or "out of memory" in text


def speed(st: Stage, s: dict) -> None:
    import jax
    import jax.numpy as jnp

    from benchmarks.bench_train import bench_inference, matmul_peak

    ed_cfg, _ = presets(s)
    st.rec.setdefault("peaks", {})
    for name, dtype, precision in (
        ("float32_highest", jnp.float32, "highest"),
        ("float32", jnp.float32, None),  # the default precision: what the float32 step runs at
        ("bfloat16", jnp.bfloat16, None),
    ):

        def peak(dtype=dtype, precision=precision):
            with precision_ctx(precision):
                return max(matmul_peak(n, reps=6, dtype=dtype) for n in s["peak_sizes"])

        value = st.attempt(f"{name} matmul peak", peak)
        if value:
            st.rec["peaks"][name] = value
    st.rec["peak_sizes"] = list(s["peak_sizes"])
    st.rec["device_kind"] = jax.devices()[0].device_kind
    st.save()
    mixed = mixed_config(ed_cfg)
    variants = [("float32", ed_cfg)]
    if mixed is None:
        st.rec["mixed_precision"] = "not available: ModelConfig has no matmul_dtype at this commit"
    elif "bfloat16" in s["variants"]:
        variants.append(("bfloat16", mixed))
    else:
        st.rec["mixed_precision"] = "left out of the dry run (the float32 step's code path)"
    st.rec.setdefault("steps", [])
    compile_s = 5.0
    for label, cfg in variants:  # the preset's batch first: the figure the bars read
        if not st.afford(f"{label} step at batch {cfg.batch_size}", 2 * compile_s):
            continue
        r = st.attempt(
            f"{label} step at batch {cfg.batch_size}",
            lambda label=label, cfg=cfg: time_step(
                st, s, label, cfg, cfg.batch_size, st.rec["peaks"]
            ),
        )
        if r:
            compile_s = max(compile_s, r["compile_s"])
            st.rec["steps"].append(r)
            st.save()
    st.rec.setdefault("inference", [])
    for with_g in s["infer_with_g"]:
        if st.afford(f"inference (with G: {with_g})", compile_s):
            r = st.attempt(
                f"inference (with G: {with_g})",
                lambda with_g=with_g: bench_inference(
                    s["preset"], ed_cfg, 1, s["infer_reps"], with_g
                ),
            )
            if r:
                st.rec["inference"].append(r)
                st.save()
    limit = device_limit()
    st.rec["device_bytes_limit"] = limit
    for label, cfg in variants:
        base = next((r for r in st.rec["steps"] if r["precision"] == label), None)
        if label in s["largest_for"] and base is not None:
            largest_batch(st, s, label, cfg, base, limit, compile_s)
    if not s["emd_points"]:
        st.rec["skipped"].append("certified EMD: left out of the dry run (compile-bound)")
    elif st.afford(f"certified EMD at {s['emd_points']}", max(3 * compile_s, 40)):
        r = st.attempt("certified EMD", lambda: certified_emd(s["emd_points"]))
        if r:
            st.rec["emd"] = r
    st.rec["status"] = "ok" if st.rec["steps"] else "failed"


def largest_batch(st: Stage, s: dict, label: str, cfg, base: dict, limit, compile_s: float):
    """The step at the largest batch that fits (`fit_batch`), 0.7 x smaller after each
    out-of-memory error, into the stage's record."""
    batch, note = fit_batch(base["memory"], base["state_bytes"], base["batch"], limit,
                            s["max_batch_cap"])  # fmt: skip
    tries = []
    while batch > base["batch"] and st.afford(f"{label} step at batch {batch}", 2 * compile_s):
        try:
            r = time_step(st, s, label, cfg, batch, st.rec["peaks"], max_s=15)
        except Exception as e:
            tries.append({"batch": batch, "error": error_text(e)})
            if not is_oom(e):
                break
            batch = int(batch * 0.7) // 8 * 8
            continue
        r.update(largest_batch=True, fit_note=note, tries=tries)
        st.rec["steps"].append(r)
        st.save()
        return
    if tries:
        st.rec["errors"].append(f"{label} largest batch: {tries}")
        st.save()


def certified_emd(n: int) -> dict:
    """The certified EMD (eq. 7) of two n-point samples of one surface, cold then warm."""
    import numpy as np

    from benchmarks.bench_train import make_batch
    from dpcgjax.losses import emd

    c = make_batch(2, 16, n, seed=9)["complete"]
    x, y = c[:1], c[1:]
    out = {"points": n}
    for run in ("first_call", "second_call"):
        t0 = time.perf_counter()
        r = emd(x, y, method="certified", return_bounds=True)
        value, lower, upper = (float(np.asarray(v)[0]) for v in r)
        out[f"{run}_s"] = round(time.perf_counter() - t0, 2)
    out.update(value=value, lower=lower, upper=upper, gap=(upper - lower) / upper)
    return out


def data(st: Stage, s: dict, work: pathlib.Path) -> None:
    """Build the base benchmark with all cores, or as many models per category as fit."""
    import trimesh

    from dpcgjax.data.build import is_built, model_data, plan
    from dpcgjax.data.partials import ray_intersector
    from dpcgjax.data.synthetic import CATEGORIES

    d = s["data"]
    categories = d["categories"] or CATEGORIES
    workers = min(d["workers"], os.cpu_count() or 1)
    root = work / "data"
    st.rec.update(root=str(root), workers=workers, categories=list(categories))
    done = read_json(root / "synthetic.json") or {}
    if done.get("per_category") and is_built(root, done["per_category"], categories=categories):
        st.rec.update(per_category=done["per_category"], status="ok", note="built before")
        return
    # One training model (8 depth views) here, to size the build to the time left.
    t0 = time.perf_counter()
    model_data(plan(10, 0, categories[:1])[0])
    per_model = time.perf_counter() - t0
    st.rec["train_model_s"] = round(per_model, 3)
    st.rec["ray_intersector"] = type(ray_intersector(trimesh.creation.box())).__module__
    # train models cost per_model, val/test ones (1 view) about a third, packing ~ 25 % more;
    # half the workers' time is counted (a build cut short leaves nothing to train on)
    per_category_s = per_model * (0.8 + 0.2 / 3) * 1.25 / (0.5 * workers)
    budget = st.left() - 5 - (8 if workers > 1 else 0)  # 8 s: the pool's workers start
    n = min(d["per_category"], int(budget / (per_category_s * len(categories))))
    st.rec.update(wanted_per_category=d["per_category"], per_category=n)
    if n < 3:
        st.rec["status"] = "skipped"
        st.rec["skipped"].append(f"{budget:.0f} s left fit {n} models per category, 3 needed")
        return
    if root.exists():
        shutil.rmtree(root)  # a build of another size, or one cut short
    cmd = [sys.executable, "-m", "dpcgjax.data", "build", "--out", str(root),
           "--per-category", str(n), "--workers", str(workers), "--quiet",
           "--categories", ",".join(categories)]  # fmt: skip
    env = dict(os.environ, JAX_PLATFORMS="cpu")  # the builders must not take the GPU
    st.save()
    rc, out = run_cmd(cmd, st.left(), env=env, cwd=REPO)
    st.rec["build_output"] = out[-500:]
    ok = rc == 0 and is_built(root, n, categories=categories)
    st.rec["status"] = "ok" if ok else ("timed out" if rc == 124 else "failed")


def train(st: Stage, s: dict, work: pathlib.Path, out: pathlib.Path, parts: pathlib.Path) -> None:
    """The preset's encoder-decoder for the time left; its weights, curves and a test figure."""
    from dpcgjax.api import WEIGHTS_DIR, save_weights
    from dpcgjax.train import ed

    built = read_json(parts / "data.json") or {}
    if built.get("status") != "ok":
        st.rec["status"] = "skipped"
        st.rec["skipped"].append(f"no data: the data stage is {built.get('status', 'not run')}")
        return
    ed_cfg, _ = presets(s)
    shipped = WEIGHTS_DIR / f"{s['preset']}.npz"
    cfg = dataclasses.replace(
        ed_cfg,
        data=dataclasses.replace(ed_cfg.data, root=built["root"]),
        n_val=s["n_val"],
        eval_points=s["eval_points"],
        eval_every=10**9,  # the loop evaluates and saves at its last step
        ckpt_every=10**9,
        init_from=s["preset"] if shipped.exists() else None,
    )
    st.rec.update(
        preset=s["preset"],
        start="shipped weights " + shipped.name if shipped.exists() else "scratch",
        n_val=s["n_val"],
        eval_points=s["eval_points"],
    )
    # after the time limit: validation, saving, the weights, the test split and its figure
    reserve = 20 + 0.3 * (s["n_val"] + 2 * s["n_test"]) if s["compare_shipped"] else 6
    limit = st.left() - reserve - 10  # 10 s: loading the data and opening the run
    if limit < 5:
        st.rec["status"] = "skipped"
        st.rec["skipped"].append(f"{limit:.0f} s of training left")
        return
    st.rec["time_limit_s"] = round(limit, 1)
    workdir = work / f"train-{s['preset']}"
    if workdir.exists():
        shutil.rmtree(workdir)  # a run of its own, not the sequel of an earlier call's
    st.save()
    summary = st.attempt("training", lambda: ed.train_and_evaluate(cfg, workdir, limit))
    if summary:
        st.rec.update(step=summary["step"], train_wall_s=summary["wall_s"], val=summary["val"])
    rows = st.attempt("metrics", lambda: train_rates(workdir / "metrics.jsonl"))
    if rows:
        st.rec.update(rows)
    for name in ("metrics.jsonl", "curves.png"):
        if (workdir / name).exists():
            shutil.copy(workdir / name, out / name)
    st.save()
    loaded = st.attempt("loading the run", lambda: ed.load_ed(workdir, which="latest"))
    if loaded is None:
        st.rec["status"] = "failed"
        return
    params, run_cfg = loaded
    weights = out / f"{s['preset']}-ed.npz"
    st.attempt("weights", lambda: save_weights(weights, params, run_cfg))
    if weights.exists():
        st.rec["weights"] = {"file": weights.name, "bytes": weights.stat().st_size}
    st.save()
    test = st.attempt("test split", lambda: test_split(st, s, params, run_cfg, out))
    if test:
        st.rec["test"] = test
    st.rec["status"] = "ok" if summary and weights.exists() else "failed"


def train_rates(path: pathlib.Path) -> dict:
    """The training rows' last loss and the median samples/s of the loop's steady state."""
    from dpcgjax.train.loop import read_metrics as rows_of

    rows = [r for r in rows_of(path, drop_torn=True) if r.get("split") == "train"]
    rates = [r["samples_per_s"] for r in rows[1:]]  # the first row holds the compile
    out = {"logged_rows": len(rows)}
    if rows:
        out["last_train"] = {k: rows[-1][k] for k in ("step", "loss") if k in rows[-1]}
    if rates:
        out["samples_per_s_median"] = statistics.median(rates)
    return out


def test_split(st: Stage, s: dict, params, cfg, out: pathlib.Path) -> dict:
    """The trained ED (N-DPC) on test-split shapes, against the shipped model on the same
    shapes, and a figure of them (partial, completion, ground truth)."""
    import numpy as np

    from dpcgjax.api import load_weights, resolve_checkpoint
    from dpcgjax.completion import complete_batch
    from dpcgjax.data.pcn import load_packed
    from dpcgjax.data.synthetic import CATEGORIES
    from dpcgjax.evaluation import EvalConfig, complete_items, evaluate
    from dpcgjax.train.ed import validation_items
    from dpcgjax.viz import plot_clouds

    partials, completes, labels = validation_items(
        load_packed(pathlib.Path(cfg.data.root), "test"), s["n_test"], cfg.seed
    )
    res = {"shapes": len(partials), "eval_points": s["eval_points"]}

    def scores(p, c):
        predict = lambda pts: np.asarray(complete_batch(p, None, pts, model_cfg=c.model)["dense"])
        ecfg = EvalConfig(n_input=c.data.n_input, eval_points=s["eval_points"], batch_size=8)
        return evaluate(predict, partials, completes, labels, ecfg), predict

    res["trained"], predict = scores(params, cfg)
    st.save()
    name = s["compare_shipped"]
    if name and st.afford(f"test split with {name}", 20):
        shipped, shipped_cfg = load_weights(resolve_checkpoint(name))[:2]
        res[name] = scores(shipped, shipped_cfg)[0]
    per_cat = {}
    for i, lab in enumerate(labels):
        per_cat.setdefault(int(lab), i)
    show = list(per_cat.values())[:8]  # one shape per category
    ecfg = EvalConfig(n_input=cfg.data.n_input, eval_points=s["eval_points"], batch_size=8)
    dense, _ = complete_items(predict, [partials[i] for i in show], ecfg)
    rows = [[partials[i], dense[k], completes[i]] for k, i in enumerate(show)]
    titles = [[f"{CATEGORIES[int(labels[i])]} partial", "completion", "ground truth"] for i in show]
    st.attempt("figure", lambda: plot_clouds(rows, titles, out / "test-split.png"))
    return res


def worker(plan_path: pathlib.Path) -> None:
    """Runs the plan's worker stages that have no final record yet, each under its deadline."""
    plan = read_json(plan_path)
    work, out = pathlib.Path(plan["work"]), pathlib.Path(plan["out"])
    parts = work / "parts"
    fault = os.environ.get(FAULT_ENV, "")
    signal.signal(signal.SIGTERM, end_children_and_exit)
    import jax

    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):  # a restarted worker reuses compiles
        jax.config.update("jax_compilation_cache_dir", str(work / "jax-cache"))
    env = {"jax": jax.__version__, "backend": jax.default_backend(), "import_cpu_s": cpu_s()}
    env["devices"] = [f"{d.platform}:{d.device_kind}" for d in jax.devices()]
    for dist in ("jaxlib", "jax-cuda13-plugin", "jax-cuda12-plugin", "flax", "optax"):
        env[dist] = installed_version(dist)
    with contextlib.suppress(Exception):
        env["environment"] = jax.print_environment_info(return_string=True)
    write_json(parts / "jax.json", env)
    s = settings(plan["dry_run"])
    for name in plan["stages"]:
        if name == "setup" or (read_json(parts / f"{name}.json") or {}).get("status") in FINAL:
            continue
        st = Stage(name, plan, parts)
        write_json(work / "progress.json", {"stage": name, "deadline": st.deadline})
        st.save()
        if fault == f"{name}:hang":
            time.sleep(10**6)
        if fault == f"{name}:crash":
            os._exit(3)
        if env["backend"] == "cpu" and not plan["dry_run"]:
            st.rec["status"] = "skipped"
            st.rec["skipped"].append("jax sees no accelerator (backend cpu); use --dry-run")
            st.save()
            continue
        try:
            if name == "correctness":
                correctness(st, s)
            elif name == "speed":
                speed(st, s)
            elif name == "data":
                data(st, s, work)
            else:
                train(st, s, work, out, parts)
        except Exception as e:
            st.rec["errors"].append(error_text(e))
            st.rec["status"] = "failed"
        if st.rec["status"] == "running":
            st.rec["status"] = "failed"
        st.save()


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


# ============================================================================= the summary


def collect(plan: dict, parts: pathlib.Path) -> dict:
    stages = {}
    for name in plan["stages"]:
        stages[name] = read_json(parts / f"{name}.json") or {"status": "not run"}
    jax_env = read_json(parts / "jax.json")
    if jax_env and "setup" in stages:
        stages["setup"]["jax"] = jax_env
    summary = {
        "commit": plan["commit"],
        "started": plan["started"],
        "budget_s": plan["budget_s"],
        "wall_s": round(now_s() - plan["t0"], 1),
        "dry_run": plan["dry_run"],
        "preset": settings(plan["dry_run"])["preset"],
        "stages": stages,
    }
    summary["bars"] = bars(stages)
    return summary


def first_step(stages: dict) -> dict | None:
    steps = stages.get("speed", {}).get("steps") or []
    return next(
        (r for r in steps if r["precision"] == "float32" and "largest_batch" not in r), None
    )


def bars(stages: dict) -> dict:
    """The issue's bars: a GPU name, the step's samples/s and MFU, GPU = CPU within tolerance."""
    gpus = stages.get("setup", {}).get("gpus") or []
    step = first_step(stages)
    check = stages.get("correctness", {})
    return {
        "gpu_name": gpus[0]["name"] if gpus else None,
        "step_samples_per_s": step["samples_per_s"] if step else None,
        "step_mfu_model": step["mfu_model"] if step else None,
        "gpu_equals_cpu_within_tolerance": check.get("passed"),
    }


def _f(v, spec: str = ".3g") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


EMD_LINE = (
    "\nCertified EMD, {points} points: {value:.5f} in [{lower:.5f}, {upper:.5f}], "
    "{first_call_s} s first call, {second_call_s} s second"
)


def format_table(summary: dict) -> str:
    st = summary["stages"]
    setup = st.get("setup", {})
    gpus = setup.get("gpus") or []
    gpu = gpus[0]["name"] if gpus else "no GPU"
    kind = "dry run on the CPU" if summary["dry_run"] else gpu
    lines = [
        f"# Device run: {kind}, preset {summary['preset']}",
        "",
        f"Commit {summary['commit']}, started {summary['started']}, budget "
        f"{summary['budget_s']:.0f} s, wall {summary['wall_s']:.0f} s.",
    ]
    if gpus:
        g = gpus[0]
        lines.append(
            f"GPU {g['name']}, driver {g['driver']} (CUDA {setup.get('driver_cuda')}), "
            f"{g['memory_mib']} MiB; jax {setup.get('jax', {}).get('jax')}"
        )
    lines += ["", "| stage | status | seconds | notes |", "|---|---|---|---|"]
    for name, rec in st.items():
        notes = "; ".join([*rec.get("errors", []), *rec.get("skipped", [])])[:300]
        lines.append(f"| {name} | {rec.get('status')} | {_f(rec.get('wall_s'), '.0f')} | {notes} |")
    check = st.get("correctness", {})
    if check.get("ed") or check.get("gan") or check.get("chamfer"):
        lines += [
            "",
            f"## Correctness: {check.get('device')} against {check.get('reference')}",
            "",
            "| step | matmuls | loss rel. diff (worst) | grad rel. L2 | bar | ok |",
            "|---|---|---|---|---|---|",
        ]
        for what in ("ed", "gan"):
            for label, r in (check.get(what) or {}).items():
                worst = max((m["rel"] for m in r["metrics"].values()), default=None)
                tol = TOL if label == "highest" else TOL_DEFAULT
                bar = f"{tol['loss_rel']:g} / {tol['grad_rel']:g}"
                lines.append(
                    f"| {what.upper()} (batch {r['batch']}) | {label} | {_f(worst, '.2e')} | "
                    f"{_f(r['grad_rel_l2'], '.2e')} | {bar} | {r.get('passed')} |"
                )
        ch = check.get("chamfer")
        if ch:
            lines.append(
                f"| chamfer brute vs cKDTree ({ch['points']} pts) | - | {_f(ch['rel'], '.2e')} | "
                f"excess {_f(ch['max_excess_distance'], '.1e')} | "
                f"{TOL['chamfer_rel']:g} / {TOL['tie_abs']:g} | {ch['passed']} |"
            )
    sp = st.get("speed", {})
    if sp.get("peaks") or sp.get("steps"):
        peaks = ", ".join(f"{k} {v / 1e12:.1f}" for k, v in sp.get("peaks", {}).items())
        lines += ["", "## Speed", "", f"Matmul peaks (TFLOP/s): {peaks or '-'}"]
        if sp.get("mixed_precision"):
            lines.append(f"Mixed precision: {sp['mixed_precision']}")
        lines += [
            "",
            "| ED step | batch | samples/s | step ms (median) | MFU model | MFU xla | compile s |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in sp.get("steps", []):
            tag = " (largest)" if r.get("largest_batch") else ""
            lines.append(
                f"| {r['precision']}{tag} | {r['batch']} | {r['samples_per_s']:.2f} | "
                f"{1e3 * r['step_s']:.1f} | {r['mfu_model']:.1%} | {r['mfu_xla']:.1%} | "
                f"{r['compile_s']:.1f} |"
            )
        for r in sp.get("inference", []):
            lines.append(
                f"\nInference, one scan ({r['model']}, {r['n_input']} -> {r['n_dense']} points): "
                f"{1e3 * r['time_s']:.1f} ms (first call {r['first_call_s']:.1f} s)"
            )
        if sp.get("emd"):
            lines.append(EMD_LINE.format(**sp["emd"]))
    tr = st.get("train", {})
    if tr.get("step") is not None:
        v = tr.get("val") or {}
        lines += [
            "",
            "## Training",
            "",
            f"{tr.get('preset')} from {tr.get('start')}: {tr['step']} steps in "
            f"{_f(tr.get('train_wall_s'), '.0f')} s, median {_f(tr.get('samples_per_s_median'))} "
            f"samples/s; validation ({tr.get('n_val')} shapes) EMD x10 {_f(v.get('emd_x10'))}, "
            f"CD-L1 x1e3 {_f(v.get('cd_l1_x1e3'))}",
        ]
        for name, m in (tr.get("test") or {}).items():
            if isinstance(m, dict):
                lines.append(
                    f"- test split, {name}: EMD x10 {_f(m.get('emd_x10'))}, CD-L1 x1e3 "
                    f"{_f(m.get('cd_l1_x1e3'))}"
                )
    b = summary["bars"]
    lines += ["", "Bars: " + ", ".join(f"{k} = {_f(v)}" for k, v in b.items()), ""]
    return "\n".join(lines)


# ============================================================================= wheelhouse


def travelling_bytes() -> int | None:
    """Bytes of the tracked and the untracked, not ignored files: what the device tool sends
    besides the carried paths (None without git)."""
    rc, out = run_cmd(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                      60, cwd=REPO)  # fmt: skip
    if rc != 0:
        return None
    files = [REPO / p for p in out.split("\0") if p]
    return sum(f.stat().st_size for f in files if f.is_file())


def make_wheelhouse(dest: pathlib.Path, names: list[str]) -> int:
    """Download the wheels of `names` (from `WHEELS`) at this checkout's installed versions."""
    dest.mkdir(parents=True, exist_ok=True)
    for old in dest.glob("*.whl"):
        old.unlink()  # one version of each: two would stop the install
    for name in names:
        if name not in WHEELS:
            print(f"wheelhouse: error: unknown package {name!r}; choose from {sorted(WHEELS)}")
            return 2
        version = installed_version(name)
        spec = f"{name}=={version}" if version else name
        cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "-q", "-d", str(dest), spec]
        if WHEELS[name]:
            cmd += ["--only-binary=:all:", "--implementation", "cp",
                    "--python-version", WHEELS[name]]  # fmt: skip
            for p in MANYLINUX:
                cmd += ["--platform", p]
        rc, out = run_cmd(cmd, 300)
        if rc != 0:
            print(f"wheelhouse: error: pip download {spec} failed: {out[-300:]}")
            return 1
    size = sum(w.stat().st_size for w in dest.glob("*.whl"))
    for w in sorted(dest.glob("*.whl")):
        print(f"  {w.name}  {w.stat().st_size / 2**20:.1f} MiB")
    tree = travelling_bytes()
    total = "" if tree is None else f"; with the working tree {(tree + size) / 2**20:.1f} MiB"
    print(f"wrote {dest}: {size / 2**20:.1f} MiB{total} (the device tool carries 64 MiB)")
    if tree is not None and (tree + size) / 2**20 > TRAVEL_LIMIT_MIB:
        print("wheelhouse: warning: over the limit; leave out embreex (WHEELS=trimesh,rtree): "
              "the data build then runs on trimesh's slower ray tracer")  # fmt: skip
    return 0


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
        say(f"{name}: {rec.get('status')} ({_f(rec.get('wall_s'), '.0f')} s)")
    print(format_table(summary))
    print(f"wrote {out / 'device'} in {now_s() - t0:.0f} s")
    return 0


def say(msg: str) -> None:
    print(f"[device-run] {msg}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
