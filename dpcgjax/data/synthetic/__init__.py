"""Procedural ShapeNet-like meshes for the eight PCN categories (stand-in for paper IV-A1's data).

Each category has a parameter sampler (`sample_params`) and a builder (`build_mesh`) that turns
the parameters into a mesh from trimesh primitives (boxes, cylinders, frusta, capsules,
ellipsoids, lofts, extrusions), concatenated without CSG. The parameters are plain JSON values
and travel in `mesh.metadata["params"]`, so tests and users can see what varied.

Frame, as ShapeNet/PCN: **+y is up**; vehicles point their nose to **+x** with their width along
z (so a KITTI car, yaw-normalised and y/z-swapped as PCN does, lands in the same frame);
furniture faces +x. `normalize` centres the bounding box at the origin and scales its longest
side to 1, so every model lies in [-0.5, 0.5]^3.

Two varieties (`VARIETIES`). "base" is the embedded benchmark's generator set and its draws are
frozen: the same seed gives the same model forever. "wide" adds sub-types where "base" is
narrow: turboprops and gliders; dining, office, arm chairs and stools; tripod, torchiere,
chandelier and balanced-arm lamps; desks, oval tops and splayed legs; wagons and pickups;
rowboats, yachts and speedboats. Cabinets and sofas are the same in both.

Layout: `primitives` (the mesh primitives and parameter draws), one module per category
(`airplane` ... `watercraft`, each with `sample(rng, variety)`, `build(params)` and
`subtype(params)`), and `registry` (the category table and the entry points re-exported here).
"""

from dpcgjax.data.synthetic.primitives import (
    Params,
    Parts,
    box,
    box_span,
    capsule,
    cylinder,
    ellipsoid,
    frustum,
    loft,
    normalize,
    prism,
    ring,
    rotated,
)
from dpcgjax.data.synthetic.registry import (
    CATEGORIES,
    GENERATORS,
    N_COMPLETE,
    SIZE_M,
    SYNSETS,
    VARIETIES,
    build_mesh,
    make_mesh,
    make_model,
    sample_complete,
    sample_params,
    subtype,
)

__all__ = [
    "CATEGORIES",
    "GENERATORS",
    "N_COMPLETE",
    "SIZE_M",
    "SYNSETS",
    "VARIETIES",
    "Params",
    "Parts",
    "box",
    "box_span",
    "build_mesh",
    "capsule",
    "cylinder",
    "ellipsoid",
    "frustum",
    "loft",
    "make_mesh",
    "make_model",
    "normalize",
    "prism",
    "ring",
    "rotated",
    "sample_complete",
    "sample_params",
    "subtype",
]
