"""The procedural category generators: normalisation, determinism, real intra-class variation."""

import json

import numpy as np
import pytest
import trimesh

from dpcgjax.data import synthetic as syn


def test_categories_match_pcn_split_file(data_files):
    """PCN's own split file is the reference for names, synsets and their order."""
    entries = json.loads((data_files / "pcn_meta" / "PCN.json").read_text())
    assert tuple(e["taxonomy_name"] for e in entries) == syn.CATEGORIES
    assert {e["taxonomy_name"]: e["taxonomy_id"] for e in entries} == syn.SYNSETS


@pytest.mark.parametrize("category", syn.CATEGORIES)
def test_model_is_normalised_and_sampled(category):
    mesh, complete = syn.make_model(category, 1)
    assert complete.shape == (16384, 3) and complete.dtype == np.float32
    lo, hi = mesh.bounds
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-9)  # bbox centred
    assert np.max(hi - lo) == pytest.approx(1.0, abs=1e-9)  # longest side 1
    assert np.all(np.abs(complete) <= 0.5 + 1e-6)
    side = complete.max(0) - complete.min(0)
    assert 0.95 < side.max() <= 1.0 + 1e-6
    # samples lie on the surface (checked on a subset; trimesh's exact closest-point query)
    _, dist, _ = trimesh.proximity.closest_point(mesh, complete[::64].astype(np.float64))
    assert dist.max() < 1e-5
    assert mesh.metadata["category"] == category and mesh.metadata["params"]


@pytest.mark.parametrize("category", syn.CATEGORIES)
def test_deterministic_by_seed(category):
    _, a = syn.make_model(category, [3, 1])
    _, b = syn.make_model(category, [3, 1])
    mesh_c, c = syn.make_model(category, [3, 2])
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert (
        syn.make_mesh(category, np.random.default_rng([3, 1])).metadata["params"]
        != mesh_c.metadata["params"]
    )


def test_vehicles_are_long_along_x_and_up_is_y():
    for category in ("car", "watercraft"):
        extents = syn.make_mesh(category, np.random.default_rng(5)).extents
        assert np.argmax(extents) == 0, category  # length along x (PCN/KITTI frame)
    # a table's top is its highest part and spans most of the footprint: +y is up
    table = syn.sample_complete(syn.make_mesh("table", np.random.default_rng(2)), 4096, 0)
    top = table[table[:, 1] > table[:, 1].max() - 0.02]
    assert np.ptp(top[:, 0]) > 0.8 * np.ptp(table[:, 0])


def _components(mesh):
    return len(mesh.split(only_watertight=False))


def test_chairs_differ_structurally():
    params = [syn.sample_params("chair", np.random.default_rng([0, 3, i])) for i in range(30)]
    assert len({p["n_legs"] for p in params}) == 3  # 4 legs, 3 legs, 5-star swivel all occur
    assert {p["arms"] for p in params} == {True, False}
    assert len({p["back"] for p in params}) == 3
    # and the parameters really change the geometry: arms add four parts, a swivel base more
    base = dict(params[0], legs="four", n_legs=4, arms=False, stretchers=False, back="solid")
    n_plain = _components(syn.build_mesh("chair", base))
    assert _components(syn.build_mesh("chair", dict(base, arms=True))) == n_plain + 4
    assert (
        _components(syn.build_mesh("chair", dict(base, legs="star", n_legs=5, leg_shape="round")))
        != n_plain
    )


@pytest.mark.parametrize(
    "category,key",
    [
        ("table", "support"),
        ("cabinet", "front"),
        ("sofa", "n_seats"),
        ("airplane", "kind"),
        ("car", "body"),
        ("lamp", "kind"),
        ("watercraft", "kind"),
    ],
)
def test_each_category_varies(category, key):
    values = {syn.sample_params(category, np.random.default_rng([1, i]))[key] for i in range(40)}
    assert len(values) >= 3, values


def test_params_are_json_serialisable():
    for category in syn.CATEGORIES:
        p = syn.sample_params(category, np.random.default_rng(0))
        assert json.loads(json.dumps(p)) == p


def test_sampling_is_area_weighted():
    # two boxes with surface areas 6 and 24: a fifth of the points belong on the small one
    small = trimesh.creation.box(extents=[1, 1, 1])
    big = trimesh.creation.box(
        extents=[2, 2, 2], transform=trimesh.transformations.translation_matrix([5, 0, 0])
    )
    pts = syn.sample_complete(
        trimesh.util.concatenate([small, big]), 20000, np.random.default_rng(0)
    )
    frac = np.mean(pts[:, 0] < 2.5)
    assert frac == pytest.approx(1 / 5, abs=0.01)


def test_bad_input_raises_value_error():
    with pytest.raises(ValueError, match="unknown category 'bicycle'"):
        syn.make_mesh("bicycle", np.random.default_rng(0))
    with pytest.raises(ValueError, match="positive"):
        syn.sample_complete(syn.make_mesh("car", np.random.default_rng(0)), 0)


# ----------------------------------------------------------------------------------------------
# The base variety is frozen; the wide one adds sub-types


def test_categories_come_from_the_pcn_table():
    from dpcgjax.data import pcn

    assert syn.CATEGORIES is pcn.CATEGORIES
    assert syn.SYNSETS == {name: tid for tid, name in pcn.TAXONOMY.items()}


# Digests of the base generators' first four models per category (params, vertices rounded to
# 1e-6, faces), taken with the generators that built the embedded set and its committed results.
# The rounded vertices get +0.0: a coordinate that is 0 up to rounding comes out +-1e-17
# depending on the BLAS kernel (trimesh turns primitives with an SVD), and -0.0 and 0.0 hash
# differently.
BASE_DIGESTS = {
    "airplane": "8711b7db5d827985",
    "cabinet": "85d3416e3123788c",
    "car": "c47634977edb839d",
    "chair": "cb97a463a01ebf6d",
    "lamp": "c5891b2f43e3a3d8",
    "sofa": "c723c5d12f8d99f4",
    "table": "6992077746f3c0ae",
    "watercraft": "30c0a0e458ab5966",
}


def test_registry_has_one_generator_module_per_category():
    """Each category is one module of the package with `sample`, `build` and `subtype`, and
    the package's entry points dispatch to it."""
    assert sorted(syn.GENERATORS) == sorted(syn.CATEGORIES)
    for name, module in syn.GENERATORS.items():
        assert module.__name__ == f"dpcgjax.data.synthetic.{name}"
        params = module.sample(np.random.default_rng([5, 1]), "wide")
        assert params == syn.sample_params(name, np.random.default_rng([5, 1]), "wide")
        assert module.subtype(params) == syn.subtype(name, params)
        assert len(module.build(params)) >= 1


@pytest.mark.parametrize("category", syn.CATEGORIES)
def test_base_variety_is_unchanged(category):
    import hashlib

    h = hashlib.sha1()
    for i in range(4):
        params = syn.sample_params(
            category, np.random.default_rng([0, syn.CATEGORIES.index(category), i])
        )
        mesh = syn.build_mesh(category, params)
        h.update(json.dumps(params, sort_keys=True).encode())
        h.update((np.round(np.asarray(mesh.vertices), 6) + 0.0).tobytes())
        h.update(np.asarray(mesh.faces, np.int64).tobytes())
    assert h.hexdigest()[:16] == BASE_DIGESTS[category]


WIDE_SUBTYPES = {
    "airplane": {"airliner", "bizjet", "fighter", "light", "turboprop", "glider"},
    "chair": {"dining", "office", "armchair", "stool"},
    "lamp": {"floor", "desk", "hanging", "table", "tripod", "torchiere", "chandelier", "architect"},
    "table": {"coffee", "dining", "bar", "desk"},
    "car": {"sedan", "hatch", "suv", "van", "sports", "wagon", "pickup"},
    "watercraft": {"motorboat", "sailboat", "ship", "canoe", "rowboat", "yacht", "speedboat"},
}


@pytest.mark.parametrize("category", sorted(WIDE_SUBTYPES))
def test_wide_variety_draws_every_subtype(category):
    params = [
        syn.sample_params(category, np.random.default_rng([4, i]), "wide") for i in range(150)
    ]
    assert {syn.subtype(category, p).split(",")[0] for p in params} == WIDE_SUBTYPES[category]
    assert all(json.loads(json.dumps(p)) == p for p in params)
    if category == "table":
        assert {p["top"] for p in params} == {"rect", "round", "oval"}
        assert {p["support"] for p in params} == {"legs", "pedestal", "trestle", "splayed", "desk"}
    if category == "airplane":  # airliners carry 2 or 4 engines under the wings
        assert {p["engines"] for p in params if p["kind"] == "airliner"} == {2, 4}
        assert {p["engine_mount"] for p in params if p["kind"] == "airliner"} == {"wing"}


def _wide(category, kind, **overrides):
    """The first wide model of sub-type `kind`, with `overrides` applied to its parameters."""
    for i in range(400):
        p = syn.sample_params(category, np.random.default_rng([7, i]), "wide")
        if syn.subtype(category, p).split(",")[0] == kind:
            return syn.build_mesh(category, dict(p, **overrides))
    raise AssertionError(f"no {kind} in 400 draws")


def _first_hit_y(mesh, x, z):
    """Height of the first surface a ray cast straight down at (x, z) meets."""
    hits, _, _ = mesh.ray.intersects_location(
        [[x, 1.0, z]], [[0.0, -1.0, 0.0]], multiple_hits=False
    )
    return float(hits[0, 1])


def test_wide_models_are_normalised():
    for category, kinds in WIDE_SUBTYPES.items():
        for kind in kinds:
            lo, hi = _wide(category, kind).bounds
            np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-9)
            assert np.max(hi - lo) == pytest.approx(1.0, abs=1e-9), (category, kind)


def test_wide_shapes_have_their_parts():
    glider = _wide("airplane", "glider")
    assert glider.extents[2] == pytest.approx(1.0) and glider.extents[0] < 0.8  # span beyond length
    # an office chair stands on five casters, 72 degrees apart
    office = syn.sample_complete(_wide("chair", "office"), 8192, 0)
    low = office[office[:, 1] < office[:, 1].min() + 0.02]
    hub = low.mean(0)  # five symmetric casters centre on the column
    angles = np.sort(np.degrees(np.arctan2(low[:, 2] - hub[2], low[:, 0] - hub[0])))
    gaps = np.diff(np.append(angles, angles[0] + 360.0))
    assert np.sum(gaps > 30.0) == 5 and len(low) > 20  # five clusters of points, no more
    # a stool has no back: nothing rises above its seat
    stool = _wide("chair", "stool", low_back=False)
    seat_top = _first_hit_y(stool, 0.0, 0.0)
    assert stool.bounds[1, 1] == pytest.approx(seat_top, abs=1e-6)
    # a pickup's load bed is open: its floor lies well below the top of its side walls
    pickup = _wide("car", "pickup", roof_rack=False)
    (x0, _, z0), (x1, _, z1) = pickup.bounds
    bed_x, wall_z = x0 + 0.15 * (x1 - x0), z0 + 0.02  # the wall, inside the wheel
    assert _first_hit_y(pickup, bed_x, 0.0) < _first_hit_y(pickup, bed_x, wall_z) - 0.05
    # a rowboat is open too: its floor boards sit below the gunwale
    rowboat = _wide("watercraft", "rowboat", thwarts=2, oars=False)
    (x0, _, _), (x1, y1, _) = rowboat.bounds
    assert _first_hit_y(rowboat, x0 + 0.35 * (x1 - x0), 0.0) < y1 - 0.05


def test_wide_is_deterministic_and_differs_from_base():
    _, a = syn.make_model("lamp", [0, 4, 1], 2048, variety="wide")
    _, b = syn.make_model("lamp", [0, 4, 1], 2048, variety="wide")
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="unknown variety 'huge'"):
        syn.make_mesh("lamp", np.random.default_rng(0), "huge")
