"""Depth back-projection against an independent ray caster; masking against cKDTree."""

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from trimesh.ray.ray_triangle import RayMeshIntersector as TriangleIntersector

from dpcgjax.data import partials as P
from dpcgjax.data.synthetic import CATEGORIES, make_mesh, make_model


@pytest.fixture(scope="module")
def chair():
    return make_mesh("chair", np.random.default_rng(11))


@pytest.fixture(scope="module")
def complete():
    return make_model("sofa", 4)[1]


def test_camera_looks_at_the_centre():
    cam = P.random_camera(np.random.default_rng(0))
    assert np.linalg.norm(cam.position) == pytest.approx(P.DISTANCE)
    np.testing.assert_allclose(cam.rotation.T @ cam.rotation, np.eye(3), atol=1e-12)
    assert np.linalg.det(cam.rotation) == pytest.approx(1.0)  # right-handed: right, down, forward
    dirs = cam.ray_directions().reshape(cam.height, cam.width, 3)
    mid = dirs[
        cam.height // 2 - 1 : cam.height // 2 + 1, cam.width // 2 - 1 : cam.width // 2 + 1
    ].mean((0, 1))
    np.testing.assert_allclose(mid / np.linalg.norm(mid), -cam.position / P.DISTANCE, atol=1e-9)


def test_depth_partial_is_the_visible_surface(chair):
    cam = P.random_camera(np.random.default_rng(3))
    pts = P.view_partial(chair, cam)
    assert pts.dtype == np.float32 and 200 < len(pts) < 5000
    # on the mesh surface
    _, dist, _ = trimesh.proximity.closest_point(chair, pts.astype(np.float64))
    assert dist.max() < 1e-5
    # and visible: the first hit of a ray from the camera towards each point is that point
    # (trimesh's pure-numpy triangle intersector, independent of the embree path used to render)
    dirs = pts - cam.position
    _, ray_idx, hits = TriangleIntersector(chair).intersects_id(
        np.broadcast_to(cam.position, dirs.shape), dirs, multiple_hits=False, return_locations=True
    )
    assert len(ray_idx) >= 0.999 * len(pts)
    err = np.linalg.norm(hits - pts[ray_idx], axis=1)
    assert np.quantile(err, 0.999) < 1e-4
    # nothing behind the surface: a point of the far side of the chair would be 1e-2 off or more
    assert err.max() < 1e-3


def test_depth_image_matches_reference_intersector(chair):
    cam = P.random_camera(np.random.default_rng(5))
    fast = P.render_depth(chair, cam)
    ref = P.render_depth(chair, cam, TriangleIntersector(chair))
    assert (fast > 0).sum() > 200
    agree = np.isclose(fast, ref, atol=1e-5)
    assert agree.mean() > 0.998  # only silhouette pixels may differ


def test_backproject_round_trips_a_plane():
    """A depth image of the plane z = 0 seen straight on comes back as that plane."""
    plane = trimesh.creation.box(extents=[4, 4, 0.001])
    cam = P.look_at([0.0, 0.0, 2.0], fov_deg=60.0)
    pts = P.view_partial(plane, cam)
    assert len(pts) == cam.width * cam.height  # the plane fills the view
    np.testing.assert_allclose(pts[:, 2], 0.0005, atol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        P.backproject(np.ones((3, 3)), cam)


def test_depth_partials_deterministic_and_sized_like_pcn():
    sizes = []
    for ci, category in enumerate(CATEGORIES):
        mesh = make_mesh(category, np.random.default_rng([0, ci]))
        views = P.depth_views(mesh, 3, np.random.default_rng(ci))
        again = P.depth_views(mesh, 3, np.random.default_rng(ci))
        for a, b in zip(views, again):
            np.testing.assert_array_equal(a, b)
        assert len({len(v) for v in views}) > 1  # sizes vary per view
        sizes += [len(v) for v in views]
    assert 500 < np.mean(sizes) < 2000  # PCN: ~1100 on average (paper: 1104)
    # depth_partial is view_partial from random_camera with the same stream
    mesh = make_mesh("car", np.random.default_rng(0))
    np.testing.assert_array_equal(
        P.depth_partial(mesh, np.random.default_rng(9)),
        P.view_partial(mesh, P.random_camera(np.random.default_rng(9))),
    )


@pytest.mark.parametrize("ratio", [0.3, 0.5, 0.6, 0.8])
def test_mask_partial_removes_exactly_the_nearest(complete, ratio):
    n = len(complete)
    kept = P.mask_partial(complete, ratio, np.random.default_rng(1))
    assert len(kept) == n - round(ratio * n) == round((1 - ratio) * n)
    centre = complete[np.random.default_rng(1).integers(n)]  # the centre mask_partial drew
    _, removed = cKDTree(complete).query(centre, k=round(ratio * n))
    expect = np.delete(complete, removed, axis=0)
    np.testing.assert_array_equal(kept, expect)  # the same points, order kept


def test_viewpoint_crop(complete):
    n = len(complete)
    view = np.array([0.0, 0.6, 0.8])
    kept = P.viewpoint_crop(complete, 0.25, np.random.default_rng(0), viewpoint=view)
    _, removed = cKDTree(complete).query(view, k=round(0.25 * n))
    np.testing.assert_array_equal(kept, np.delete(complete, removed, axis=0))
    # random viewpoints: the count, and the removed points face the viewpoint
    for seed in range(3):
        kept = P.viewpoint_crop(complete, 0.5, np.random.default_rng(seed))
        assert len(kept) == n - round(0.5 * n)
        v = P.random_direction(np.random.default_rng(seed))
        gone = np.array(sorted(set(map(tuple, complete)) - set(map(tuple, kept))))
        assert (gone @ v).mean() > (kept @ v).mean()


def test_masking_bad_input(complete):
    rng = np.random.default_rng(0)
    for ratio in (1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="ratio"):
            P.mask_partial(complete, ratio, rng)
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        P.mask_partial(complete[:, :2], 0.5, rng)
    with pytest.raises(ValueError, match="leaves nothing"):
        P.mask_partial(complete[:1], 0.6, rng)
    with pytest.raises(ValueError, match="viewpoint"):
        P.viewpoint_crop(complete, 0.5, rng, viewpoint=[1.0, 0.0])
    with pytest.raises(ValueError, match="fov_deg"):
        P.random_camera(rng, fov_deg=190)
