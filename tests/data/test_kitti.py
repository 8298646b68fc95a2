"""PCN's KITTI normalisation, the format's files, and the LiDAR simulator."""

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from dpcgjax.data import kitti
from dpcgjax.data.partials import ray_intersector
from dpcgjax.io import read_points


def pcn_normalize(partial, bbox):
    """PCN's test_kitti.py, transcribed: the reference the module must match."""
    bbox = bbox.copy()
    center = (bbox.min(0) + bbox.max(0)) / 2
    bbox -= center
    yaw = np.arctan2(bbox[3, 1] - bbox[0, 1], bbox[3, 0] - bbox[0, 0])
    rotation = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    bbox = np.dot(bbox, rotation)
    scale = bbox[3, 0] - bbox[0, 0]
    partial = np.dot(partial - center, rotation) / scale
    return np.dot(partial, [[1, 0, 0], [0, 0, 1], [0, 1, 0]])


def box_car():
    """A box-with-cabin car in PCN's frame (+y up, nose +x, width along z), length 1."""
    body = trimesh.creation.box(extents=(1.0, 0.2, 0.42))
    cabin = trimesh.creation.box(extents=(0.5, 0.15, 0.38))
    cabin.apply_translation((-0.05, 0.175, 0.0))
    return kitti.canonical_car(trimesh.util.concatenate([body, cabin]))


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def test_normalize_matches_pcn_and_inverts(rng):
    for _ in range(5):
        corners = kitti.box_corners(
            rng.uniform(-30, 30, 3), rng.uniform(-np.pi, np.pi), *rng.uniform(1.5, 5, 3)
        )
        pts = rng.uniform(-30, 30, (200, 3))
        norm, t = kitti.normalize(pts, corners)
        np.testing.assert_allclose(norm, pcn_normalize(pts, corners), atol=1e-5)
        np.testing.assert_allclose(kitti.denormalize(norm, t), pts, atol=1e-4)  # float32 at |p|~30
        np.testing.assert_allclose(
            kitti.normalize(kitti.denormalize(norm, t), corners)[0], norm, atol=1e-5
        )


def test_normalized_box_is_pcn_frame():
    corners = kitti.box_corners((10.0, -4.0, -1.0), np.pi / 2, 4.0, 1.8, 1.5)
    box, t = kitti.normalize(corners, corners)
    assert t.scale == pytest.approx(4.0) and t.yaw == pytest.approx(np.pi / 2)
    np.testing.assert_allclose(box[3] - box[0], [1, 0, 0], atol=1e-6)  # length along +x, 1
    np.testing.assert_allclose(box.max(0) - box.min(0), [1, 1.5 / 4, 1.8 / 4], atol=1e-6)  # up is y
    assert (box[4:, 1] > box[:4, 1]).all()  # the top face is at +y


def test_files_round_trip(tmp_path, rng):
    corners = kitti.box_corners((1.5, 2.5, -1.0), 0.3, 4.1, 1.7, 1.4)
    np.testing.assert_array_equal(
        kitti.read_bbox(kitti.write_bbox(tmp_path / "b.txt", corners)), corners
    )
    names = [kitti.car_id(f, 3) for f in range(4)]
    assert kitti.read_tracklet(kitti.write_tracklet(tmp_path / "t.txt", names)) == names
    poses = {
        "frame_0_car_1": kitti.KittiTransform((1.0, 2.0, 3.0), 0.7, 4.0).pose,
        "frame_0_car_2": np.eye(4),
    }
    back = kitti.read_poses(kitti.write_poses(tmp_path / "p.txt", poses))
    assert list(back) == list(poses)
    for k in poses:
        np.testing.assert_array_equal(back[k], poses[k])
    assert kitti.parse_car_id("frame_12_car_3") == (12, 3)


def test_file_errors(tmp_path):
    (tmp_path / "b.txt").write_text("1 2 3\n4 5 6\n")
    with pytest.raises(ValueError, match=r"b.txt: expected 8 rows of 3"):
        kitti.read_bbox(tmp_path / "b.txt")
    (tmp_path / "t.txt").write_text("frame_0_car_1\ncar one\n")
    with pytest.raises(ValueError, match=r"t.txt: line 2 is 'car one'"):
        kitti.read_tracklet(tmp_path / "t.txt")
    (tmp_path / "p.txt").write_text("frame_0_car_1 1 2 3\n")
    with pytest.raises(ValueError, match=r"p.txt: line 1 must be"):
        kitti.read_poses(tmp_path / "p.txt")
    with pytest.raises(ValueError, match="not a KITTI car id"):
        kitti.parse_car_id("car_3")
    with pytest.raises(FileNotFoundError, match="no such box file"):
        kitti.read_bbox(tmp_path / "none.txt")
    with pytest.raises(ValueError, match=r"normalize expects points of shape \[N, 3\]"):
        kitti.normalize(np.zeros((4, 2)), kitti.box_corners((0, 0, 0), 0.0, 4, 2, 1.5))
    with pytest.raises(ValueError, match=r"8 finite corners \[8, 3\]"):
        kitti.normalize(np.zeros((4, 3)), np.zeros((4, 3)))


def test_scan_is_sparse_and_on_the_surface(rng):
    car = box_car()
    lidar = kitti.Lidar(range_noise=0.0)
    for dist, yaw in [(10.0, 0.3), (20.0, 2.0), (35.0, -1.0)]:
        pose = kitti.KittiTransform((dist, 3.5, -lidar.height + 0.35 * 4.2 / 2), yaw, 4.2)
        scan = kitti.simulate_scan(car, pose, lidar, rng)
        assert 10 <= len(scan) <= 2000, (dist, len(scan))
        _, d, _ = trimesh.proximity.closest_point(kitti.place(car, pose), scan)
        assert d.max() < 1e-4  # metres
        # Normalised with its box, the scan lies on the canonical car.
        norm, _ = kitti.normalize(scan, kitti.box_of(car, pose))
        assert trimesh.proximity.closest_point(car, norm)[1].max() < 1e-4
        # Only the side facing the sensor is seen: every hit point faces the origin.
        _, _, tri = trimesh.proximity.closest_point(kitti.place(car, pose), scan)
        normals = kitti.place(car, pose).face_normals[tri]
        assert (np.einsum("ij,ij->i", normals, -scan) > -1e-6).all()
    near = kitti.simulate_scan(car, kitti.KittiTransform((10.0, 3.5, -1.0), 0.0, 4.2), lidar, rng)
    far = kitti.simulate_scan(car, kitti.KittiTransform((30.0, 3.5, -1.0), 0.0, 4.2), lidar, rng)
    assert len(near) > 4 * len(far)  # ~1/d^2


def test_cars_occlude_each_other_and_noise_is_along_the_beam(rng):
    car = box_car()
    lidar = kitti.Lidar(range_noise=0.0)
    behind = kitti.KittiTransform((20.0, 0.0, -1.0), 0.0, 4.2)
    front = kitti.KittiTransform((10.0, 0.0, -1.0), 0.0, 4.2)
    alone = kitti.simulate_scan(car, behind, lidar, np.random.default_rng(1))
    shared = kitti.simulate_frame([car, car], [front, behind], lidar, np.random.default_rng(1))
    assert len(shared[1]) < 0.5 * len(alone)
    noisy = kitti.simulate_scan(
        car, behind, kitti.Lidar(range_noise=0.02), np.random.default_rng(1)
    )
    assert len(noisy) == len(alone)
    delta = np.linalg.norm(noisy, axis=1) - np.linalg.norm(alone, axis=1)
    assert 0.01 < delta.std() < 0.03
    np.testing.assert_allclose(
        noisy / np.linalg.norm(noisy, axis=1, keepdims=True),
        alone / np.linalg.norm(alone, axis=1, keepdims=True),
        atol=1e-5,
    )


def test_embree_and_numpy_intersectors_agree(rng):
    pytest.importorskip("embreex")
    from trimesh.ray.ray_pyembree import RayMeshIntersector as Embree
    from trimesh.ray.ray_triangle import RayMeshIntersector as Numpy

    mesh = kitti.place(box_car(), kitti.KittiTransform((8.0, 1.0, -1.0), 0.5, 4.2))
    assert isinstance(ray_intersector(mesh), Embree)
    rays = kitti.lidar_rays(
        kitti.Lidar(elevations_deg=tuple(np.linspace(0, -15, 12)), azimuth_res_deg=1.0)
    )
    hits = [
        cls(mesh).intersects_location(np.zeros_like(rays), rays, multiple_hits=False)
        for cls in (Embree, Numpy)
    ]
    (pa, ra, _), (pb, rb, _) = hits
    assert 20 < len(ra) == len(rb)
    np.testing.assert_allclose(pa[np.argsort(ra)], pb[np.argsort(rb)], atol=1e-4)


def test_lidar_pattern():
    lidar = kitti.Lidar()
    assert len(lidar.elevations_deg) == 64
    assert max(lidar.elevations_deg) == pytest.approx(2.0) and min(
        lidar.elevations_deg
    ) == pytest.approx(-24.8)
    rays = kitti.lidar_rays(lidar)
    assert rays.shape == (64 * 1800, 3)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    with pytest.raises(ValueError, match="azimuth_res_deg"):
        kitti.Lidar(azimuth_res_deg=0.0)


def test_build_kitti_writes_the_format(tmp_path):
    pytest.importorskip("dpcgjax.data.synthetic")
    root = tmp_path / "kitti"
    summary = kitti.build_kitti(root, n_tracklets=3, frames_per_tracklet=3, seed=1, progress=False)
    assert summary["tracklets"] == 3 and summary["cars"] == 9
    assert 10 <= summary["points_min"] and summary["points_max"] <= 3000
    ids = json.loads((root / "KITTI.json").read_text())[0]["test"]
    assert len(ids) == 9 and all((root / "cars" / f"{n}.pcd").exists() for n in ids)
    tracklets = dict(kitti.iter_tracklets(root))
    assert sorted(tracklets) == [0, 1, 2]
    for k, cars in tracklets.items():
        assert [kitti.parse_car_id(c.name) for c in cars] == [(f, k) for f in range(3)]
        gt = cKDTree(read_points(root / "complete" / f"tracklet_{k}.pcd"))
        for c in cars:
            t = kitti.transform_from_box(c.corners)
            pose = kitti.read_poses(root / "poses" / f"frame_{kitti.parse_car_id(c.name)[0]}.txt")[
                c.name
            ]
            np.testing.assert_allclose(t.pose, pose, atol=1e-9)  # the box says where the car is
            assert 3.8 <= t.scale <= 4.8
            norm, _ = kitti.normalize(c.points, c.corners)
            assert gt.query(norm)[0].max() < 0.04  # on the car: GT spacing ~0.01, noise 0.005
        # consecutive frames move the car by 0.4-1.2 m (4-12 m/s at 10 Hz)
        poses = [kitti.transform_from_box(c.corners).pose for c in cars]
        steps = [np.linalg.norm(b[:3, 3] - a[:3, 3]) for a, b in zip(poses, poses[1:])]
        assert all(0.35 < s < 1.25 for s in steps)
    again = tmp_path / "again"
    kitti.build_kitti(again, n_tracklets=3, frames_per_tracklet=3, seed=1, progress=False)
    assert (again / "cars" / "frame_2_car_1.pcd").read_bytes() == (
        root / "cars" / "frame_2_car_1.pcd"
    ).read_bytes()


def test_to_box_frame_inverts_denormalize(rng):
    t = kitti.KittiTransform((12.0, -3.0, -0.8), 1.1, 4.3)
    pts = rng.uniform(-0.5, 0.5, (100, 3))
    np.testing.assert_allclose(kitti.to_box_frame(kitti.denormalize(pts, t), t), pts, atol=1e-6)


def test_lidar_partial_is_a_sparse_one_sided_scan():
    car = box_car()
    scan = kitti.lidar_partial(car, np.random.default_rng(3), 4.5, distance=(3.0, 4.0))
    again = kitti.lidar_partial(car, np.random.default_rng(3), 4.5, distance=(3.0, 4.0))
    np.testing.assert_array_equal(scan, again)
    assert scan.dtype == np.float32 and 100 < len(scan) < 4000
    # on the surface, up to the range noise (0.02 m on a 4.5 m car)
    _, dist, _ = trimesh.proximity.closest_point(car, scan.astype(np.float64))
    assert dist.max() < 4 * 0.02 / 4.5
    # one side only: much of the car is farther than 5 cm from any scanned point
    surface = trimesh.sample.sample_surface(car, 4000, seed=0)[0]
    covered = cKDTree(scan).query(surface)[0] < 0.05
    assert 0.1 < covered.mean() < 0.75
    with pytest.raises(ValueError, match="fewer than"):
        kitti.lidar_partial(car, np.random.default_rng(0), 0.05, distance=(50.0, 60.0))
