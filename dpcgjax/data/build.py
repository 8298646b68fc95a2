"""Build the embedded synthetic benchmark in PCN's on-disk layout (paper IV-A1, synthesised).

For each category, `per_category` procedural models are split into train / val / test
(val = test = max(1, round(0.1 * N)), train the rest). Every model gets a 16384-point ground
truth and depth partials (8 views in train, view 00 in val/test, as PCN):

    DIR/{train,val,test}/partial/<synset>/<model_id>/NN.pcd
    DIR/{train,val,test}/complete/<synset>/<model_id>.pcd
    DIR/PCN.json                      (PCN's split-file schema)
    DIR/cache/{train,val,test}.npz    (dpcgjax.data.pcn.pack_split)
    DIR/synthetic.json                (the build parameters)

Model `i` of category `c` draws all its randomness from `default_rng([seed, c, i])` (shape and
ground truth) and `default_rng([seed, c, i, 1])` (views), so the set depends on the seed only,
never on the worker order. A model is written into a temporary folder and renamed into place,
its ground truth last, so an interrupted build resumes where it stopped.

`variety="wide"` builds the wider generator set (`synthetic.VARIETIES`) into its own folder
(``data/synthetic-wide`` by default) and adds sparse LiDAR partials after the depth views
(`LIDAR_VIEWS`: views 08-09 in train, 01 in val/test; `kitti.lidar_partial`, drawn from
`default_rng([seed, c, i, 2])`). PCN's loaders read every train view but only view 00 of val
and test, so validation and test scores stay on depth views. The manifest records the variety;
the default ("base") build's files and manifest are unchanged by it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import multiprocessing
import os
import pathlib
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence

import numpy as np
from tqdm.auto import tqdm

from dpcgjax.data.partials import N_VIEWS, depth_views
from dpcgjax.data.pcn import SPLITS, cache_path, pack_split
from dpcgjax.data.synthetic import CATEGORIES, N_COMPLETE, SIZE_M, SYNSETS, VARIETIES, make_model

DEFAULT_PER_CATEGORY = 200  # 1600 models, 10240 train views
VIEWS_PER_SPLIT = {"train": N_VIEWS, "val": 1, "test": 1}
LIDAR_VIEWS = {"train": 2, "val": 1, "test": 1}  # the wide build's, after the depth views
MANIFEST = "synthetic.json"
ENV_ROOT = "DPCGJAX_DATA"


@dataclasses.dataclass(frozen=True)
class ModelTask:
    """One model to write: which category and index, which split, and its seed."""

    category: str
    index: int
    split: str
    seed: int
    variety: str = "base"

    @property
    def model_id(self) -> str:
        return f"syn_{self.category}_{self.index:05d}"

    @property
    def rng_key(self) -> list[int]:
        return [self.seed, CATEGORIES.index(self.category), self.index]

    @property
    def n_views(self) -> tuple[int, int]:
        """(depth views, LiDAR views) of this model."""
        lidar = LIDAR_VIEWS[self.split] if self.variety == "wide" else 0
        return VIEWS_PER_SPLIT[self.split], lidar


def default_root(variety: str = "base") -> pathlib.Path:
    """`$DPCGJAX_DATA` if set, else ``data/synthetic``; the wide build is its ``-wide`` sibling."""
    _check_variety(variety)
    root = pathlib.Path(os.environ.get(ENV_ROOT) or "data/synthetic")
    return root if variety == "base" else root.with_name(f"{root.name}-{variety}")


def _check_variety(variety: str) -> str:
    if variety not in VARIETIES:
        raise ValueError(f"unknown variety {variety!r}; choose from {VARIETIES}")
    return variety


def split_sizes(per_category: int) -> dict[str, int]:
    """Models per split for one category: val = test = max(1, round(0.1 N)), train the rest."""
    if per_category < 3:
        raise ValueError(
            f"per_category must be at least 3 (one model per split), got {per_category}"
        )
    n_eval = max(1, round(0.1 * per_category))
    return {"train": per_category - 2 * n_eval, "val": n_eval, "test": n_eval}


def _check_categories(categories: Sequence[str]) -> tuple[str, ...]:
    categories = tuple(categories)
    unknown = [c for c in categories if c not in CATEGORIES]
    if unknown or not categories:
        raise ValueError(
            f"unknown or no categories {unknown or list(categories)}; choose from {CATEGORIES}"
        )
    return tuple(c for c in CATEGORIES if c in categories)  # PCN order, no repeats


def plan(
    per_category: int, seed: int = 0, categories: Sequence[str] = CATEGORIES, variety: str = "base"
) -> list[ModelTask]:
    """Every model of a build: per category, indices 0.. go to train, then val, then test."""
    sizes = split_sizes(per_category)
    _check_variety(variety)
    tasks = []
    for category in _check_categories(categories):
        index = 0
        for split in SPLITS:
            for _ in range(sizes[split]):
                tasks.append(ModelTask(category, index, split, int(seed), variety))
                index += 1
    return tasks


def model_paths(root: pathlib.Path, task: ModelTask) -> tuple[pathlib.Path, list[pathlib.Path]]:
    """(ground-truth file, view files) of `task` under `root`."""
    synset = SYNSETS[task.category]
    complete = root / task.split / "complete" / synset / f"{task.model_id}.pcd"
    folder = root / task.split / "partial" / synset / task.model_id
    return complete, [folder / f"{v:02d}.pcd" for v in range(sum(task.n_views))]


def is_done(root: pathlib.Path, task: ModelTask) -> bool:
    """True when the model's ground truth and all its views are on disk."""
    complete, views = model_paths(root, task)
    return complete.exists() and all(v.exists() for v in views)


def model_data(task: ModelTask) -> tuple[np.ndarray, list[np.ndarray]]:
    """(complete [16384, 3], views [K_v, 3] each) of a task, computed from its seed alone.

    The views are the depth views, then (wide builds) the LiDAR views.
    """
    mesh, complete = make_model(task.category, task.rng_key, N_COMPLETE, task.variety)
    n_depth, n_lidar = task.n_views
    views = depth_views(mesh, n_depth, np.random.default_rng([*task.rng_key, 1]))
    if n_lidar:
        from dpcgjax.data.kitti import lidar_partial

        rng = np.random.default_rng([*task.rng_key, 2])
        views += [lidar_partial(mesh, rng, SIZE_M[task.category]) for _ in range(n_lidar)]
    return complete, views


def write_model(root: pathlib.Path, task: ModelTask) -> str:
    """Compute and write one model atomically (views first, the ground truth last); its id."""
    from dpcgjax.io import write_points

    complete, views = model_data(task)
    complete_path, view_paths = model_paths(root, task)
    tmp_root = root / ".tmp"
    tmp_root.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=f"{task.model_id}-", dir=tmp_root))
    try:
        for path, view in zip(view_paths, views):
            write_points(tmp / "partial" / path.name, view)
        write_points(tmp / "complete.pcd", complete)
        folder = view_paths[0].parent
        if folder.exists():  # left by an interrupted write: its ground truth never landed
            shutil.rmtree(folder)
        folder.parent.mkdir(parents=True, exist_ok=True)
        complete_path.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp / "partial", folder)
        os.replace(tmp / "complete.pcd", complete_path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return task.model_id


def _write_model_job(args: tuple[str, ModelTask]) -> str:
    return write_model(pathlib.Path(args[0]), args[1])


def _worker_init(parent: int) -> None:
    """A pool worker leaves Ctrl-C to its parent (which stops the pool) and ends, silently,
    once its parent is gone (a kill -9): no orphan goes on writing and printing tracebacks."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):  # the kernel kills it with its parent, at once
        import ctypes

        try:
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:
        os._exit(1)

    def watch():  # elsewhere (and as a fallback): poll
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


class BuildInterrupted(KeyboardInterrupt):
    """A build stopped by SIGTERM or Ctrl-C; what is finished stays, a re-run resumes."""

    def __init__(self, signum: int):
        super().__init__(f"build interrupted by signal {signum}")
        self.signum = signum


@contextlib.contextmanager
def _stop_on_signals() -> Iterator[None]:
    """SIGTERM raises `BuildInterrupted` (as Ctrl-C raises KeyboardInterrupt), so the pool is
    stopped and every temporary file is removed by the code that made it."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise BuildInterrupted(signum)

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


# The temporary files of `pack_split` (``<split>.npz.tmp-<pid>`` and its raw arrays).
_PACK_TMP = re.compile(r"^(?:train|val|test)\.npz\.(?:tmp|complete|partial_points)-(\d+)$")


def remove_stale_files(root: pathlib.Path) -> list[pathlib.Path]:
    """Removes the packing files that a killed build left in ``root/cache`` (those of a process
    that no longer runs; a live concurrent build keeps its own). Returns what was removed."""
    removed = []
    cache = root / "cache"
    for path in sorted(cache.iterdir()) if cache.is_dir() else ():
        m = _PACK_TMP.match(path.name)
        if m is None or _alive(int(m.group(1))):
            continue
        path.unlink(missing_ok=True)
        removed.append(path)
    return removed


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _manifest(
    per_category: int, seed: int, categories: tuple[str, ...], variety: str = "base"
) -> dict:
    found = {
        "per_category": int(per_category),
        "seed": int(seed),
        "categories": list(categories),
        "n_complete": N_COMPLETE,
        "views": VIEWS_PER_SPLIT,
    }
    if variety != "base":  # the base manifest stays as every existing build wrote it
        found.update(variety=variety, lidar_views=LIDAR_VIEWS)
    return found


def _read_manifest(root: pathlib.Path) -> dict | None:
    path = root / MANIFEST
    return json.loads(path.read_text()) if path.exists() else None


def _check_manifest(root: pathlib.Path, wanted: dict) -> None:
    if root.exists() and not root.is_dir():
        raise ValueError(f"{root} is a file; the synthetic build needs a folder there")
    found = _read_manifest(root)
    if found is not None and found != wanted:
        raise ValueError(
            f"{root} already holds a synthetic build with "
            f"per_category={found.get('per_category')}, "
            f"seed={found.get('seed')}, categories={found.get('categories')}, "
            f"variety={found.get('variety', 'base')}; asked for "
            f"per_category={wanted['per_category']}, seed={wanted['seed']}, "
            f"categories={wanted['categories']}, variety={wanted.get('variety', 'base')}. "
            "Choose another output folder or delete this one."
        )
    if found is None and root.exists() and any(root.iterdir()):
        raise ValueError(
            f"{root} exists, is not empty and is not a synthetic build (no {MANIFEST}); "
            "choose an empty or new output folder"
        )


def write_split_file(root: pathlib.Path, tasks: Sequence[ModelTask]) -> pathlib.Path:
    """Write ``root/PCN.json``: a list of {taxonomy_id, taxonomy_name, train, val, test}."""
    entries = []
    for category in dict.fromkeys(t.category for t in tasks):
        ids = {
            s: [t.model_id for t in tasks if t.category == category and t.split == s]
            for s in SPLITS
        }
        entries.append({"taxonomy_id": SYNSETS[category], "taxonomy_name": category, **ids})
    path = root / "PCN.json"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(entries, indent=4))
    os.replace(tmp, path)
    return path


def build(
    out: str | os.PathLike | None = None,
    per_category: int = DEFAULT_PER_CATEGORY,
    seed: int = 0,
    workers: int | None = None,
    categories: Sequence[str] = CATEGORIES,
    progress: bool = True,
    variety: str = "base",
) -> pathlib.Path:
    """Build (or resume) the synthetic benchmark at `out` and pack its split caches.

    Args:
      out: output folder (default `default_root(variety)`).
      per_category: models per category, split as `split_sizes`.
      seed: dataset seed; the same seed gives the same files.
      workers: processes (default: all cores); 1 runs in this process.
      categories: a subset of `CATEGORIES` (tests build one or two).
      progress: show tqdm bars.
      variety: "base" (the embedded benchmark) or "wide" (more sub-types, LiDAR partials).

    Returns:
      The dataset root.
    """
    root = pathlib.Path(out) if out is not None else default_root(variety)
    categories = _check_categories(categories)
    if int(seed) != seed or seed < 0:  # checked before anything is written
        raise ValueError(f"seed must be a whole number >= 0, got {seed}")
    tasks = plan(per_category, seed, categories, variety)
    workers = (os.cpu_count() or 1) if workers is None else int(workers)
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    wanted = _manifest(per_category, seed, categories, variety)
    _check_manifest(root, wanted)
    if workers > 1 and not _spawn_is_safe():
        return _build_in_subprocess(
            root, per_category, seed, workers, categories, progress, variety
        )
    root.mkdir(parents=True, exist_ok=True)
    (root / MANIFEST).write_text(json.dumps(wanted, indent=2))
    remove_stale_files(root)
    with _stop_on_signals():
        _write_and_pack(root, tasks, workers, progress)
    return root


def _write_and_pack(
    root: pathlib.Path, tasks: list[ModelTask], workers: int, progress: bool
) -> None:
    todo = [t for t in tasks if not is_done(root, t)]
    bar = tqdm(
        total=len(tasks),
        initial=len(tasks) - len(todo),
        desc="synthetic models",
        unit="model",
        disable=not progress,
    )
    with bar:
        if workers == 1 or len(todo) <= 1:
            for task in todo:
                write_model(root, task)
                bar.update()
        else:
            # spawn, not fork: the caller may have started JAX's threads
            ctx = multiprocessing.get_context("spawn")
            with ctx.Pool(min(workers, len(todo)), _worker_init, (os.getpid(),)) as pool:
                for _ in pool.imap_unordered(
                    _write_model_job, [(str(root), t) for t in todo], chunksize=1
                ):
                    bar.update()
    shutil.rmtree(root / ".tmp", ignore_errors=True)
    write_split_file(root, tasks)
    for split in SPLITS:
        pack_split(root, split, progress=progress)


def _spawn_is_safe() -> bool:
    """Whether spawn workers may start here: each one re-imports the caller's `__main__`, which
    re-runs a user's script that has no `if __name__ == "__main__":` guard (and with it, its
    training). Safe: no main file (a notebook, `python -c`) or one of this package's CLIs."""
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    if getattr(main, "__file__", None) is None:
        return True
    return spec is not None and spec.name.split(".")[0] == "dpcgjax"


def _build_in_subprocess(
    root: pathlib.Path,
    per_category: int,
    seed: int,
    workers: int,
    categories: tuple[str, ...],
    progress: bool,
    variety: str = "base",
) -> pathlib.Path:
    """`python -m dpcgjax.data build` in a child process, whose workers never see user code."""
    env = dict(os.environ)
    package_parent = str(pathlib.Path(__file__).resolve().parents[2])  # the folder above dpcgjax/
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_parent, env.get("PYTHONPATH")) if p)
    cmd = [
        sys.executable,
        "-m",
        "dpcgjax.data",
        "build",
        "--out",
        str(root),
        "--per-category",
        str(per_category),
        "--seed",
        str(seed),
        "--workers",
        str(workers),
        "--categories",
        ",".join(categories),
        "--variety",
        variety,
    ]
    with _stop_on_signals():
        child = subprocess.Popen(cmd + ([] if progress else ["--quiet"]), env=env)
        try:
            returncode = child.wait()
        except BaseException:  # stopped: the child stops too, cleaning up after itself
            child.terminate()
            child.wait()
            raise
    if returncode != 0:
        raise ValueError(
            f"building the synthetic data in {root} failed (status {returncode}; "
            "its error is above); re-run to resume it"
        )
    return root


def is_built(
    root: str | os.PathLike,
    per_category: int | None = None,
    seed: int | None = None,
    categories: Sequence[str] | None = CATEGORIES,
    variety: str | None = None,
) -> bool:
    """True when `root` holds a finished build (with these parameters, where not None)."""
    root = pathlib.Path(root)
    found = _read_manifest(root)
    if found is None or not (root / "PCN.json").exists():
        return False
    found = {"variety": "base", **found}
    wanted_categories = None if categories is None else list(_check_categories(categories))
    for key, value in (
        ("per_category", per_category),
        ("seed", seed),
        ("categories", wanted_categories),
        ("variety", variety),
    ):
        if value is not None and found.get(key) != value:
            return False
    return all(cache_path(root, s).exists() for s in SPLITS)


def build_root(
    per_category: int = DEFAULT_PER_CATEGORY, seed: int = 0, variety: str = "base"
) -> pathlib.Path:
    """Where `ensure_dataset(None, ...)` keeps the default build of these parameters (whether
    or not it is built): `default_root(variety)`, or its ``-n<N>-s<seed>`` sibling."""
    base = default_root(variety)
    if (per_category, seed) == (DEFAULT_PER_CATEGORY, 0):
        return base
    return base.with_name(f"{base.name}-n{per_category}-s{seed}")


def ensure_dataset(
    root: str | os.PathLike | None = None,
    per_category: int | None = None,
    seed: int | None = None,
    workers: int | None = None,
    progress: bool = True,
    variety: str | None = None,
) -> pathlib.Path:
    """The synthetic benchmark's root, built (or resumed) first if it is not finished.

    With `root=None` the default build (`DEFAULT_PER_CATEGORY`, seed 0) lives at
    `default_root(variety)`; other sizes or seeds get a sibling ``<default_root>-n<N>-s<seed>``,
    so builds of different sizes never collide. With an explicit `root`, `per_category=None`,
    `seed=None` or `variety=None` accept what `root` holds (a new build uses
    `DEFAULT_PER_CATEGORY`, seed 0 and the base variety), and a build there with other
    parameters raises ValueError.
    """
    if root is None:
        per_category = DEFAULT_PER_CATEGORY if per_category is None else per_category
        seed = 0 if seed is None else seed
        root = build_root(per_category, seed, "base" if variety is None else variety)
    root = pathlib.Path(root)
    found = _read_manifest(root) or {}
    per_category = (
        found.get("per_category", DEFAULT_PER_CATEGORY) if per_category is None else per_category
    )
    seed = found.get("seed", 0) if seed is None else seed
    variety = found.get("variety", "base") if variety is None else variety
    if is_built(root, per_category, seed, variety=variety):
        return root.absolute()  # recorded by runs: it must not depend on the working directory
    return build(root, per_category, seed, workers, progress=progress, variety=variety).absolute()
