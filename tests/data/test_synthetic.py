"""The procedural category generators: normalisation, determinism, real intra-class variation."""

import json

import numpy as np
import pytest
import trimesh

from dpcgjax.data import synthetic as syn


def test_categories_match_pcn_split_file(shared_data):
    """PCN's own split file is the reference for names, synsets and their order."""
    entries = json.loads((shared_data / "pcn_meta" / "PCN.json").read_text())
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
    assert syn.make_mesh(category, np.random.default_rng([3, 1])).metadata["params"] != mesh_c.metadata["params"]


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
    assert _components(syn.build_mesh("chair", dict(base, legs="star", n_legs=5, leg_shape="round"))) != n_plain


@pytest.mark.parametrize("category,key", [("table", "support"), ("cabinet", "front"), ("sofa", "n_seats"),
                                          ("airplane", "kind"), ("car", "body"), ("lamp", "kind"),
                                          ("watercraft", "kind")])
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
    big = trimesh.creation.box(extents=[2, 2, 2], transform=trimesh.transformations.translation_matrix([5, 0, 0]))
    pts = syn.sample_complete(trimesh.util.concatenate([small, big]), 20000, np.random.default_rng(0))
    frac = np.mean(pts[:, 0] < 2.5)
    assert frac == pytest.approx(1 / 5, abs=0.01)


def test_bad_input_raises_value_error():
    with pytest.raises(ValueError, match="unknown category 'bicycle'"):
        syn.make_mesh("bicycle", np.random.default_rng(0))
    with pytest.raises(ValueError, match="positive"):
        syn.sample_complete(syn.make_mesh("car", np.random.default_rng(0)), 0)
