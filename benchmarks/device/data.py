"""The data stage: the embedded base benchmark, sized to the stage's time."""

from __future__ import annotations

import os
import pathlib
import shutil
import sys
import time

from benchmarks.device.commands import run_cmd
from benchmarks.device.plan import REPO, Stage, read_json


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
