"""The PCN dataset on disk, and a packed per-split cache that loads in one step.

Layouts read (``root`` is the dataset folder, ``split`` one of train/val/test):

* PCN as PoinTr/GRNet/SnowflakeNet ship it:
  ``{split}/partial/<synset>/<model_id>/NN.pcd`` (views 00..07 in train, 00 in val/test) and
  ``{split}/complete/<synset>/<model_id>.pcd`` (16384 points).
* PCN's original test folder: ``test/partial/<synset>/<model_id>.pcd`` (one view).
* Completion3D: ``{split}/partial/<synset>/<model_id>.h5`` and ``{split}/gt/<synset>/<model_id>.h5``
  (key ``data``, 2048 points).

Models come from a PCN.json-style split file (default ``root/PCN.json``); without one, they
are found by listing ``{split}/partial/<synset>/``. Model ids repeat across synsets in PCN
(a chair and a sofa share one), so a model is always the pair (taxonomy_id, model_id).

The cache ``root/cache/<split>.npz`` is an uncompressed npz: its two big arrays are
memory-mapped straight out of the zip, so loading the 5.7 GB PCN train split is instant.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import zipfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import NamedTuple

import numpy as np
from tqdm.auto import tqdm

from dpcgjax.io import POINT_EXTS, read_points

# The 8 PCN categories, in PCN's order (its PCN.json): the one category table of the package.
# A label is an index into CATEGORIES; dpcgjax.data.synthetic derives its names from here.
TAXONOMY = {
    "02691156": "airplane",
    "02933112": "cabinet",
    "02958343": "car",
    "03001627": "chair",
    "03636649": "lamp",
    "04256520": "sofa",
    "04379243": "table",
    "04530566": "watercraft",
}
CATEGORIES = tuple(TAXONOMY.values())
SPLITS = ("train", "val", "test")
_LABEL = {tid: i for i, tid in enumerate(TAXONOMY)}
_CACHE_VERSION = 1


class Sample(NamedTuple):
    """One partial view and its model's ground truth."""

    partial: np.ndarray  # [K, 3] float32, K varies
    complete: np.ndarray  # [G, 3] float32 (G = 16384 for PCN, 2048 for Completion3D)
    taxonomy_id: str
    model_id: str
    view: int


def load_split_file(path: str | os.PathLike) -> list[dict]:
    """Parses and validates a PCN.json-style split file.

    Args:
      path: a JSON list of ``{taxonomy_id, taxonomy_name, train: [...], val: [...], test: [...]}``.

    Returns:
      The entries, each with all three split lists (a missing one becomes ``[]``).

    Raises:
      FileNotFoundError: no such file.
      ValueError: not JSON, wrong structure, repeated taxonomy or repeated model id in a split.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: split file not found; expected a PCN.json-style file")
    try:
        entries = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{path}: expected a non-empty JSON list of taxonomy entries")
    out, seen = [], set()
    for i, entry in enumerate(entries):
        where = f"{path}: entry {i}"
        if not isinstance(entry, dict) or not isinstance(entry.get("taxonomy_id"), str):
            raise ValueError(f"{where}: expected an object with a string 'taxonomy_id'")
        tid = entry["taxonomy_id"]
        if tid in seen:
            raise ValueError(f"{where}: taxonomy_id {tid!r} appears twice")
        seen.add(tid)
        clean = {
            "taxonomy_id": tid,
            "taxonomy_name": str(entry.get("taxonomy_name", TAXONOMY.get(tid, tid))),
        }
        if not any(s in entry for s in SPLITS):
            raise ValueError(f"{where} ({tid}): has none of the split lists {SPLITS}")
        for split in SPLITS:
            ids = entry.get(split, [])
            if not isinstance(ids, list) or not all(isinstance(m, str) and m for m in ids):
                raise ValueError(f"{where} ({tid}): '{split}' must be a list of model id strings")
            if len(set(ids)) != len(ids):
                dup = next(m for m in ids if ids.count(m) > 1)
                raise ValueError(f"{where} ({tid}): model {dup!r} is listed twice in '{split}'")
            clean[split] = list(ids)
        out.append(clean)
    return out


def iter_pcn(
    root: str | os.PathLike,
    split: str,
    split_file: str | os.PathLike | None = None,
    taxonomies: Iterable[str] | None = None,
) -> Iterator[Sample]:
    """Yields every (partial view, ground truth) pair of a split: all views in train, one in
    val/test.

    Args:
      root: the dataset folder (holding ``train/ val/ test/``).
      split: "train", "val" or "test".
      split_file: a PCN.json-style file; default ``root/PCN.json`` if it exists, else the
        models found on disk.
      taxonomies: keep only these taxonomy ids or names (e.g. ``["car", "03001627"]``).

    Yields:
      ``Sample(partial [K, 3], complete [G, 3], taxonomy_id, model_id, view)``, model by model
      in split-file order, views in file-name order.
    """
    for tid, mid, complete, views in _iter_models(root, split, split_file, taxonomies):
        for view, partial in views:
            yield Sample(partial, complete, tid, mid, view)


@dataclass(frozen=True, eq=False)
class PackedSplit:
    """A whole split in flat arrays: V partial views of M models.

    Attributes:
      complete: ``[M, G, 3] float32`` ground truths (G = 16384 for PCN).
      partial_points: ``[P, 3] float32``, all partial views concatenated.
      partial_offsets: ``[V + 1] int64``; view v is ``partial_points[off[v]:off[v + 1]]``.
      partial_model: ``[V] int32``, the model (row of ``complete``) of each view.
      partial_view: ``[V] int16``, the view number (the NN of ``NN.pcd``).
      taxonomy_ids: ``[M] str``.
      model_ids: ``[M] str``.
    """

    complete: np.ndarray
    partial_points: np.ndarray
    partial_offsets: np.ndarray
    partial_model: np.ndarray
    partial_view: np.ndarray
    taxonomy_ids: np.ndarray
    model_ids: np.ndarray

    def __post_init__(self):
        m, v = len(self.complete), len(self.partial_model)
        problems = []
        if self.complete.ndim != 3 or self.complete.shape[2] != 3:
            problems.append(f"complete has shape {self.complete.shape}, expected [M, G, 3]")
        if self.partial_points.ndim != 2 or self.partial_points.shape[1] != 3:
            problems.append(
                f"partial_points has shape {self.partial_points.shape}, expected [P, 3]"
            )
        if self.partial_offsets.shape != (v + 1,) or self.partial_view.shape != (v,):
            problems.append("partial_offsets / partial_view do not match partial_model's length")
        elif self.partial_offsets[0] != 0 or self.partial_offsets[-1] != len(self.partial_points):
            problems.append("partial_offsets do not span partial_points")
        elif np.any(np.diff(self.partial_offsets) <= 0):
            problems.append("a partial view has zero points (offsets not increasing)")
        if len(self.taxonomy_ids) != m or len(self.model_ids) != m:
            problems.append("taxonomy_ids / model_ids do not match complete's length")
        if v and (self.partial_model.min() < 0 or self.partial_model.max() >= m):
            problems.append("partial_model indexes past complete")
        if problems:
            raise ValueError("inconsistent PackedSplit: " + "; ".join(problems))

    def __len__(self) -> int:
        return len(self.partial_model)

    @property
    def n_models(self) -> int:
        return len(self.complete)

    @cached_property  # fine on a frozen dataclass: it writes __dict__, not the fields
    def labels(self) -> np.ndarray:
        """``[M] int32``: each model's index in CATEGORIES (-1 for a synset outside PCN's 8)."""
        return np.array([_LABEL.get(str(t), -1) for t in self.taxonomy_ids], dtype=np.int32)

    def partial(self, i: int) -> np.ndarray:
        """View ``i``'s points, ``[K_i, 3] float32`` (a view into ``partial_points``)."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"view {i} out of range for a split of {len(self)} views")
        i = int(i) % len(self)
        return self.partial_points[self.partial_offsets[i] : self.partial_offsets[i + 1]]


def cache_path(root: str | os.PathLike, split: str) -> Path:
    """Where `pack_split` writes a split's cache by default: ``root/cache/<split>.npz``."""
    return Path(root) / "cache" / f"{split}.npz"


def pack_split(
    root: str | os.PathLike,
    split: str,
    split_file: str | os.PathLike | None = None,
    out: str | os.PathLike | None = None,
    progress: bool = True,
) -> Path:
    """Scans a split (as `iter_pcn`) and writes its `PackedSplit` cache atomically.

    Memory stays at one model: ground truths stream into the npz, partials into a temporary
    file first. The npz is written to ``<out>.tmp-<pid>`` and renamed over ``out`` at the end,
    so a reader never sees half a cache.

    Args:
      root: the dataset folder.
      split: "train", "val" or "test".
      split_file: as in `iter_pcn`.
      out: the cache file (default ``root/cache/<split>.npz``).
      progress: show a tqdm bar over models.

    Returns:
      The path of the cache.
    """
    root = Path(root)
    out = Path(out) if out is not None else cache_path(root, split)
    models = _model_list(root, split, split_file, None)
    if not models:
        raise ValueError(f"{root}: split {split!r} lists no models; nothing to pack")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f"{out.name}.tmp-{os.getpid()}")
    raw = {
        k: out.with_name(f"{out.name}.{k}-{os.getpid()}") for k in ("complete", "partial_points")
    }
    offsets, view_model, view_ids, size = [0], [], [], None
    try:
        # Stream both big arrays to raw files first; the zip gets them when their shapes are known.
        with open(raw["complete"], "wb") as fc, open(raw["partial_points"], "wb") as fp:
            for m, (tid, mid) in enumerate(
                tqdm(models, desc=f"pack {split}", unit="model", disable=not progress)
            ):
                complete, views = _read_model(root, split, tid, mid)
                size = len(complete) if size is None else size
                if len(complete) != size:
                    raise ValueError(
                        f"{_complete_path(root, split, tid, mid)}: has {len(complete)} "
                        f"points, earlier ground truths have {size}; a split needs one size"
                    )
                fc.write(complete.astype("<f4").tobytes())
                for view, partial in views:
                    fp.write(partial.astype("<f4").tobytes())
                    offsets.append(offsets[-1] + len(partial))
                    view_model.append(m)
                    view_ids.append(view)
        shapes = {"complete": (len(models), size, 3), "partial_points": (offsets[-1], 3)}
        small = {
            "partial_offsets": np.asarray(offsets, np.int64),
            "partial_model": np.asarray(view_model, np.int32),
            "partial_view": np.asarray(view_ids, np.int16),
            "taxonomy_ids": np.asarray([t for t, _ in models], dtype=str),
            "model_ids": np.asarray([i for _, i in models], dtype=str),
            "source": np.asarray(_fingerprint(root, split_file, split)),
            "version": np.asarray(_CACHE_VERSION),
        }
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
            for name, shape in shapes.items():
                with (
                    zf.open(f"{name}.npy", "w", force_zip64=True) as f,
                    open(raw[name], "rb") as src,
                ):
                    _write_npy_header(f, shape, np.float32)
                    while chunk := src.read(1 << 24):
                        f.write(chunk)
            for name, arr in small.items():
                with zf.open(f"{name}.npy", "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, arr, allow_pickle=False)
        os.replace(tmp, out)
    finally:
        for p in (tmp, *raw.values()):
            if p.exists():
                p.unlink()
    return out


def load_packed(
    root: str | os.PathLike,
    split: str,
    split_file: str | os.PathLike | None = None,
    *,
    cache: str | os.PathLike | None = None,
    mmap: bool = True,
    progress: bool = True,
) -> PackedSplit:
    """Loads a split's cache, (re)building it first if missing, older than the split file, or
    built from a different split file.

    Args:
      root: the dataset folder.
      split: "train", "val" or "test".
      split_file: as in `iter_pcn`.
      cache: the cache file (default ``root/cache/<split>.npz``; set it when root is read-only).
      mmap: memory-map ``complete`` and ``partial_points`` (read-only) instead of reading them.
      progress: show a bar if the cache has to be built.
    """
    root = Path(root)
    _check_split(root, split)
    path = Path(cache) if cache is not None else cache_path(root, split)
    sf = _split_file(root, split_file)
    stale = not path.exists() or (sf is not None and path.stat().st_mtime < sf.stat().st_mtime)
    if not stale:
        with np.load(path, allow_pickle=False) as z:
            stale = (int(z["version"]) != _CACHE_VERSION if "version" in z else True) or str(
                z["source"]
            ) != _fingerprint(root, split_file, split)
    if stale:
        pack_split(root, split, split_file, out=path, progress=progress)
    return read_packed(path, mmap=mmap)


def read_packed(path: str | os.PathLike, mmap: bool = True) -> PackedSplit:
    """Reads a cache file written by `pack_split` (no staleness check)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no packed cache here; build it with pack_split")
    names = [f.name for f in PackedSplit.__dataclass_fields__.values()]
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [n for n in names if n not in z]
            if missing:
                raise ValueError(
                    f"{path}: not a packed split (missing {missing}); delete it to rebuild"
                )
            arrays = {n: z[n] for n in names if not (mmap and n in ("complete", "partial_points"))}
        if mmap:
            arrays.update(
                {n: _mmap_member(path, f"{n}.npy") for n in ("complete", "partial_points")}
            )
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise ValueError(f"{path}: corrupt packed cache ({e}); delete it to rebuild") from e
    return PackedSplit(**arrays)


# ---------------------------------------------------------------------------------------------
# Finding models on disk


def _check_split(root: Path, split: str) -> None:
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: dataset folder not found")
    if not (root / split).is_dir():
        raise FileNotFoundError(
            f"{root / split}: split folder not found; expected the PCN layout "
            f"{split}/partial/<synset>/... under {root}"
        )


def _split_file(root: Path, split_file) -> Path | None:
    if split_file is not None:
        if not Path(split_file).is_file():
            raise FileNotFoundError(f"{split_file}: split file not found")
        return Path(split_file)
    default = root / "PCN.json"
    return default if default.is_file() else None


def _fingerprint(root: Path, split_file, split: str) -> str:
    """Identifies what a cache was built from: the split file's content hash, or the listing."""
    sf = _split_file(root, split_file)
    if sf is None:
        listing = "\n".join(f"{t}/{m}" for t, m in _model_list(root, split, None, None))
        return f"{split}:listing:{hashlib.sha1(listing.encode()).hexdigest()}"
    return f"{split}:sha1:{hashlib.sha1(sf.read_bytes()).hexdigest()}"


def _wanted(taxonomies, entries: dict[str, str]) -> set[str] | None:
    if taxonomies is None:
        return None
    by_name = {name: tid for tid, name in entries.items()}
    wanted = set()
    for t in taxonomies:
        if t in entries:
            wanted.add(t)
        elif t in by_name:
            wanted.add(by_name[t])
        else:
            raise ValueError(
                f"unknown taxonomy {t!r}; expected one of {sorted(entries)} or {sorted(by_name)}"
            )
    return wanted


def _model_list(root: Path, split: str, split_file, taxonomies) -> list[tuple[str, str]]:
    """(taxonomy_id, model_id) of every model of the split, checking their taxonomy folders."""
    root = Path(root)
    _check_split(root, split)
    sf = _split_file(root, split_file)
    partial_dir = root / split / "partial"
    if sf is not None:
        entries = load_split_file(sf)
        listed = {e["taxonomy_id"]: e[split] for e in entries}
        names = {e["taxonomy_id"]: e["taxonomy_name"] for e in entries}
    else:
        if not partial_dir.is_dir():
            raise FileNotFoundError(f"{partial_dir}: not found (and no PCN.json in {root})")
        listed = {
            d.name: sorted(
                {
                    p.name if p.is_dir() else p.stem
                    for p in d.iterdir()
                    if p.is_dir() or p.suffix.lower() in POINT_EXTS
                }
            )
            for d in sorted(partial_dir.iterdir())
            if d.is_dir()
        }
        names = {t: TAXONOMY.get(t, t) for t in listed}
    wanted = _wanted(taxonomies, names)
    models = []
    for tid, ids in listed.items():
        if (wanted is not None and tid not in wanted) or not ids:
            continue
        if not (partial_dir / tid).is_dir():
            raise FileNotFoundError(
                f"{partial_dir / tid}: taxonomy folder missing ({names[tid]}, "
                f"{len(ids)} {split} models listed in {sf})"
            )
        models.extend((tid, mid) for mid in ids)
    return models


def _complete_path(root: Path, split: str, tid: str, mid: str) -> Path:
    base = root / split
    for cand in (
        base / "complete" / tid / f"{mid}.pcd",
        base / "gt" / tid / f"{mid}.h5",
        base / "complete" / tid / f"{mid}.h5",
    ):
        if cand.is_file():
            return cand
    raise FileNotFoundError(
        f"{base / 'complete' / tid / (mid + '.pcd')}: ground truth of model "
        f"{tid}/{mid} ({split}) not found (nor Completion3D's gt/{tid}/{mid}.h5)"
    )


def _view_paths(root: Path, split: str, tid: str, mid: str) -> list[tuple[int, Path]]:
    """(view, path) of a model's partials: ``NN.pcd`` files (all in train, the first otherwise)."""
    base = root / split / "partial" / tid
    folder = base / mid
    if folder.is_dir():
        views = sorted(
            (int(p.stem), p)
            for p in folder.iterdir()
            if p.stem.isdigit() and p.suffix.lower() in POINT_EXTS
        )
        if not views:
            raise FileNotFoundError(
                f"{folder}: holds no view files NN.pcd (model {tid}/{mid}, {split})"
            )
        return views if split == "train" else views[:1]
    for ext in (".pcd", ".h5"):  # PCN's original test layout; Completion3D
        if (base / f"{mid}{ext}").is_file():
            return [(0, base / f"{mid}{ext}")]
    raise FileNotFoundError(
        f"{folder}: partial views of model {tid}/{mid} ({split}) not found "
        f"(nor {mid}.pcd / {mid}.h5 beside it)"
    )


def _read_model(root: Path, split: str, tid: str, mid: str):
    """``(complete [G, 3], [(view, partial [K, 3]), ...])`` of one model."""
    complete = read_points(_complete_path(root, split, tid, mid))
    views = [(v, read_points(p)) for v, p in _view_paths(root, split, tid, mid)]
    return complete, views


def _iter_models(root, split, split_file, taxonomies):
    root = Path(root)
    for tid, mid in _model_list(root, split, split_file, taxonomies):
        complete, views = _read_model(root, split, tid, mid)
        yield tid, mid, complete, views


# ---------------------------------------------------------------------------------------------
# npz streaming and memory-mapping


def _write_npy_header(f, shape: tuple[int, ...], dtype) -> None:
    header = {
        "descr": np.lib.format.dtype_to_descr(np.dtype(dtype).newbyteorder("<")),
        "fortran_order": False,
        "shape": tuple(int(s) for s in shape),
    }
    np.lib.format.write_array_header_2_0(f, header)


def _mmap_member(path: Path, name: str) -> np.ndarray:
    """A read-only memmap of an uncompressed npz member (its bytes lie contiguous in the zip)."""
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo(name)
    if info.compress_type != zipfile.ZIP_STORED:
        raise ValueError(f"{path}: member {name} is compressed; cannot memory-map it")
    with open(path, "rb") as f:
        f.seek(info.header_offset)
        local = f.read(30)
        if local[:4] != b"PK\x03\x04":
            raise ValueError(f"{path}: bad zip local header for {name}")
        name_len, extra_len = struct.unpack("<HH", local[26:30])
        f.seek(info.header_offset + 30 + name_len + extra_len)
        version = np.lib.format.read_magic(f)
        read_header = {
            (1, 0): np.lib.format.read_array_header_1_0,
            (2, 0): np.lib.format.read_array_header_2_0,
        }[version]
        shape, fortran, dtype = read_header(f)
        offset = f.tell()
    if fortran:
        raise ValueError(f"{path}: member {name} is Fortran-ordered")
    if int(np.prod(shape)) == 0:
        return np.zeros(shape, dtype)
    return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape)
