"""The worker process: the plan's stages after set-up, each under its deadline (the process that
watches it imports no JAX)."""

from __future__ import annotations

import contextlib
import os
import pathlib
import signal
import time

from benchmarks.device.checks import correctness
from benchmarks.device.commands import end_children_and_exit
from benchmarks.device.data import data
from benchmarks.device.plan import (
    FAULT_ENV,
    FINAL,
    Stage,
    cpu_s,
    error_text,
    read_json,
    settings,
    write_json,
)
from benchmarks.device.setup import installed_version
from benchmarks.device.speed import speed
from benchmarks.device.train import train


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
