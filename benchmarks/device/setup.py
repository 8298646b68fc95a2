"""The set-up stage (the GPU, this Python's packages, the wheelhouse's install) and
`make wheelhouse`, which fills the wheelhouse."""

from __future__ import annotations

import importlib.metadata
import os
import pathlib
import re
import sys
import zipfile

from benchmarks.device.commands import run_cmd
from benchmarks.device.plan import REPO, now_s, write_json

# What `make wheelhouse` fetches: what the GPU image lacks (its packages: docs/gpu.md). None:
# a wheel for any Python; a version: the binary wheel for that CPython (the image's python3).
WHEELS = {"trimesh": None, "rtree": None, "embreex": "3.12"}
MANYLINUX = ("manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_17_x86_64")
TRAVEL_LIMIT_MIB = 64.0  # what the device tool carries: tracked + untracked files + carried paths
# Where each module named on the command line imports from (a wheel's module = its name).
IMPORT_PROBE = (
    "import importlib, sys\nfor m in sys.argv[1:]: print(m, importlib.import_module(m).__file__)"
)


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
