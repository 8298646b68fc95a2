"""The category registry: one generator module per PCN category, and the public entry points.

Each module in `GENERATORS` has `sample(rng, variety)`, `build(params)` and `subtype(params)`.
"""

from __future__ import annotations

from collections.abc import Sequence
from types import ModuleType

import numpy as np
import trimesh

import dpcgjax.data.synthetic.airplane as airplane
import dpcgjax.data.synthetic.cabinet as cabinet
import dpcgjax.data.synthetic.car as car
import dpcgjax.data.synthetic.chair as chair
import dpcgjax.data.synthetic.lamp as lamp
import dpcgjax.data.synthetic.sofa as sofa
import dpcgjax.data.synthetic.table as table
import dpcgjax.data.synthetic.watercraft as watercraft
from dpcgjax.data.pcn import CATEGORIES, TAXONOMY
from dpcgjax.data.synthetic.primitives import Params, normalize

SYNSETS = {name: taxonomy_id for taxonomy_id, name in TAXONOMY.items()}  # name -> synset
N_COMPLETE = 16384  # PCN's ground-truth size
VARIETIES = ("base", "wide")
# A typical longest side in metres, so a simulated LiDAR sees each category at a real scale.
SIZE_M = {
    "airplane": 15.0,
    "cabinet": 1.2,
    "car": 4.5,
    "chair": 0.9,
    "lamp": 1.5,
    "sofa": 2.0,
    "table": 1.4,
    "watercraft": 8.0,
}


GENERATORS: dict[str, ModuleType] = {
    "airplane": airplane,
    "cabinet": cabinet,
    "car": car,
    "chair": chair,
    "lamp": lamp,
    "sofa": sofa,
    "table": table,
    "watercraft": watercraft,
}


def _check(category: str, variety: str = "base") -> None:
    if category not in GENERATORS:
        raise ValueError(f"unknown category {category!r}; expected one of {CATEGORIES}")
    if variety not in VARIETIES:
        raise ValueError(f"unknown variety {variety!r}; expected one of {VARIETIES}")


def sample_params(category: str, rng: np.random.Generator, variety: str = "base") -> Params:
    """Draw the shape parameters of one `category` model (a JSON-serialisable dict).

    `variety` picks the generator set (`VARIETIES`): "base" is the embedded benchmark's,
    "wide" adds sub-types (see the package docstring). "base" draws never change.
    """
    _check(category, variety)
    return GENERATORS[category].sample(rng, variety)


def build_mesh(category: str, params: Params) -> trimesh.Trimesh:
    """The normalised mesh of `params` (from `sample_params`), with them in `mesh.metadata`."""
    _check(category)
    mesh = trimesh.util.concatenate(GENERATORS[category].build(params))
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    mesh = normalize(mesh)
    mesh.metadata.update(category=category, params=params)
    return mesh


def subtype(category: str, params: Params) -> str:
    """A short name for what `params` builds, e.g. "glider", "pickup", "dining, round pedestal"."""
    _check(category)
    return GENERATORS[category].subtype(params)


def make_mesh(category: str, rng: np.random.Generator, variety: str = "base") -> trimesh.Trimesh:
    """A random ShapeNet-like mesh of `category`: +y up, nose/front at +x, inside [-0.5, 0.5]^3."""
    return build_mesh(category, sample_params(category, rng, variety))


def sample_complete(
    mesh: trimesh.Trimesh, n: int = N_COMPLETE, rng: np.random.Generator | int | None = None
) -> np.ndarray:
    """Sample the ground truth: `n` points uniform on the surface (area-weighted),
    [n, 3] float32."""
    if n <= 0:
        raise ValueError(f"n must be a positive number of points, got {n}")
    points, _ = trimesh.sample.sample_surface(mesh, n, seed=rng)
    return np.asarray(points, dtype=np.float32)


def make_model(
    category: str, seed: int | Sequence[int], n: int = N_COMPLETE, variety: str = "base"
) -> tuple[trimesh.Trimesh, np.ndarray]:
    """A (mesh, complete [n, 3] float32) pair, deterministic by `seed` (an int or a list of
    ints)."""
    rng = np.random.default_rng(seed)
    mesh = make_mesh(category, rng, variety)
    return mesh, sample_complete(mesh, n, rng)
