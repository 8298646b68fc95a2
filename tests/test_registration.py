import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from dpcgjax import registration as reg
from dpcgjax.data import kitti
from dpcgjax.io import read_points


def _random_rotation(rng, degrees):
    axis = rng.normal(size=3)
    return Rotation.from_rotvec(np.deg2rad(degrees) * axis / np.linalg.norm(axis)).as_matrix()


@pytest.fixture(scope="module")
def car_scan(example_scans):
    return read_points(example_scans / "car.pcd").astype(np.float64)


@pytest.mark.parametrize("seed,degrees", [(0, 10.0), (1, 15.0), (2, 20.0)])
def test_icp_recovers_a_rigid_motion_of_a_real_scan(car_scan, seed, degrees):
    rng = np.random.default_rng(seed)
    R_true = _random_rotation(rng, degrees)
    extent = np.ptp(car_scan, axis=0).max()
    t_true = rng.normal(size=3) * 0.5 * extent
    target = car_scan @ R_true.T + t_true
    R, t, info = reg.icp(car_scan, target)
    assert reg.rotation_error_deg(R, R_true) < 0.5
    assert reg.translation_error(t, t_true) < 0.01 * extent
    assert info["rmse"] < 1e-3 * extent and info["iters"] <= 50
    # Without the centroid alignment the same start is far away: that step matters.
    R0, t0, _ = reg.icp(car_scan, target, iters=1, centroid_align=False)
    assert reg.translation_error(t0, t_true) > 0.05 * extent
    # Started at the answer, ICP stays there.
    R1, t1, info1 = reg.icp(
        car_scan, target, init=reg.to_matrix(R_true, t_true), centroid_align=False
    )
    assert info1["iters"] <= 2 and info1["converged"] and info1["rmse"] < 1e-9


def test_icp_is_order_free_and_trimmed_icp_ignores_outliers(car_scan):
    rng = np.random.default_rng(3)
    R_true = _random_rotation(rng, 12.0)
    t_true = np.array([0.1, -0.05, 0.2])
    extent = np.ptp(car_scan, axis=0).max()
    target = rng.permutation(car_scan @ R_true.T + t_true)
    R, t, _ = reg.icp(car_scan, target)
    assert reg.rotation_error_deg(R, R_true) < 0.5
    # The source also holds a blob of clutter (10 %) that the target lacks: plain ICP is
    # pulled off by it, trimmed ICP drops its pairs and recovers the motion.
    blob = (
        rng.normal(size=(len(car_scan) // 10, 3)) * 0.05 * extent
        + np.array([0.8, 0.0, 0.0]) * extent
    )
    source = np.concatenate([car_scan, blob])
    R_plain, t_plain, _ = reg.icp(source, target)
    R_trim, t_trim, info = reg.icp(source, target, max_dist=0.05 * extent)
    assert reg.translation_error(t_plain, t_true) > 0.05 * extent
    assert reg.rotation_error_deg(R_trim, R_true) < 0.5
    assert reg.translation_error(t_trim, t_true) < 0.01 * extent
    assert info["inliers"] == len(car_scan)


def test_kabsch_fixes_reflections():
    rng = np.random.default_rng(4)
    src = rng.normal(size=(50, 3))
    R, t = reg.kabsch(
        src, src * np.array([1.0, 1.0, -1.0])
    )  # a mirror image: best rotation, never det -1
    assert np.isclose(np.linalg.det(R), 1.0)
    R_true = _random_rotation(rng, 70.0)
    R, t = reg.kabsch(src, src @ R_true.T + 3.0)
    np.testing.assert_allclose(R, R_true, atol=1e-10)
    np.testing.assert_allclose(t, 3.0, atol=1e-10)


def test_quaternion_and_trace_forms_agree():
    rng = np.random.default_rng(5)
    R1 = Rotation.random(200, random_state=6).as_matrix()
    R2 = Rotation.random(200, random_state=7).as_matrix()
    # include near-identity and near-180-degree pairs
    R2[:20] = R1[:20] @ np.stack([_random_rotation(rng, d) for d in np.linspace(0.01, 1, 20)])
    R2[20:40] = R1[20:40] @ np.stack(
        [_random_rotation(rng, d) for d in np.linspace(179, 179.99, 20)]
    )
    q1, q2 = reg.matrix_to_quat(R1), reg.matrix_to_quat(R2)
    trace = reg.rotation_error_trace(R1, R2)
    quat = reg.rotation_error_quat(q1, q2)
    np.testing.assert_allclose(quat, trace, atol=1e-5)
    np.testing.assert_allclose(
        reg.rotation_error_quat(q1, q2, as_printed=True), 2 * trace, atol=1e-5
    )
    # the angle is also scipy's magnitude of R1 R2^T (an independent reference)
    ref = np.degrees(Rotation.from_matrix(R1 @ np.swapaxes(R2, 1, 2)).magnitude())
    np.testing.assert_allclose(trace, ref, atol=1e-5)
    # quaternion helpers: round trip, and scipy's (x, y, z, w) up to sign
    np.testing.assert_allclose(reg.quat_to_matrix(q1), R1, atol=1e-12)
    sp = Rotation.from_matrix(R1).as_quat()[:, [3, 0, 1, 2]]
    np.testing.assert_allclose(np.abs(np.sum(sp * q1, -1)), 1.0, atol=1e-12)
    assert (q1[:, 0] >= 0).all()


def test_identity_and_known_errors():
    R = _random_rotation(np.random.default_rng(8), 33.0)
    assert reg.rotation_error_deg(R, R) == pytest.approx(0.0, abs=1e-5)
    assert reg.rotation_error_quat(reg.matrix_to_quat(R), -reg.matrix_to_quat(R)) == pytest.approx(
        0.0, abs=1e-5
    )
    Rz = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    assert reg.rotation_error_deg(Rz, np.eye(3)) == pytest.approx(30.0)
    assert reg.translation_error(np.array([1.0, 2.0, 2.0]), np.zeros(3)) == pytest.approx(3.0)
    np.testing.assert_allclose(
        reg.translation_error(np.ones((4, 3)), np.zeros((4, 3))), np.sqrt(3.0)
    )


def test_bad_inputs_raise_value_errors():
    pts = np.random.default_rng(0).normal(size=(20, 3))
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        reg.icp(pts[:, :2], pts)
    with pytest.raises(ValueError, match="at least 3"):
        reg.icp(pts[:2], pts)
    with pytest.raises(ValueError, match="NaN"):
        reg.icp(np.full((5, 3), np.nan), pts)
    with pytest.raises(ValueError, match="max_dist"):
        reg.icp(pts, pts + 100.0, centroid_align=False, max_dist=1e-3)
    with pytest.raises(ValueError, match="init"):
        reg.icp(pts, pts, init=np.eye(3))
    with pytest.raises(ValueError, match="iters"):
        reg.icp(pts, pts, iters=0)
    with pytest.raises(ValueError, match="not a rotation"):
        reg.rotation_error_deg(2 * np.eye(3), np.eye(3))
    with pytest.raises(ValueError, match="zero quaternion"):
        reg.quat_to_matrix(np.zeros(4))
    with pytest.raises(ValueError, match="one pose per frame"):
        reg.register_tracklet([pts, pts], [np.eye(4)])
    with pytest.raises(ValueError, match="at least 2 frames"):
        reg.register_tracklet([pts], [np.eye(4)])


@pytest.fixture(scope="module")
def sim_kitti(tmp_path_factory):
    pytest.importorskip("dpcgjax.data.synthetic")
    root = tmp_path_factory.mktemp("kitti") / "kitti"
    # seed 7 puts the car on a curved road (radius ~99 m), so it turns between frames too
    kitti.build_kitti(root, n_tracklets=1, frames_per_tracklet=3, seed=7, progress=False)
    ((k, cars),) = list(kitti.iter_tracklets(root))
    return root, k, cars


def test_gt_relative_transform_moves_the_car_onto_the_next_frame(sim_kitti):
    root, k, cars = sim_kitti
    assert len(cars) == 3
    poses = reg.tracklet_poses(root, [c.name for c in cars])
    complete = read_points(root / "complete" / f"tracklet_{k}.pcd")  # normalised car frame
    for a, b in zip(range(2), range(1, 3)):
        R, t = reg.relative_transform(poses[a], poses[b])
        assert reg.translation_error(t, np.zeros(3)) > 0.2  # the car moved (>= 4 m/s at 10 Hz)
        assert reg.rotation_error_deg(R, np.eye(3)) > 0.1  # and turned
        # the complete car placed by frame a's box, moved by the GT, is the car placed by b's box
        car_a = kitti.denormalize(complete, kitti.transform_from_box(cars[a].corners)).astype(
            np.float64
        )
        car_b = kitti.denormalize(complete, kitti.transform_from_box(cars[b].corners)).astype(
            np.float64
        )
        np.testing.assert_allclose(car_a @ R.T + t, car_b, atol=1e-3)
        # ... and frame b's LiDAR hits lie on it (range noise 2 cm), but not on the unmoved car
        near, _ = cKDTree(car_a @ R.T + t).query(cars[b].points)
        stale, _ = cKDTree(car_a).query(cars[b].points)
        assert np.median(near) < 0.05 and np.median(stale) > 0.1
        # the inverse convention would be wrong
        R_inv, t_inv = reg.relative_transform(poses[b], poses[a])
        assert np.abs(car_a @ R_inv.T + t_inv - car_b).max() > 0.2


def test_register_tracklet_on_a_simulated_tracklet(sim_kitti):
    root, k, cars = sim_kitti
    poses = reg.tracklet_poses(root, [c.name for c in cars])
    results = reg.register_tracklet([c.points for c in cars], poses)
    assert [r["pair"] for r in results] == [(0, 1), (1, 2)]
    for r in results:
        assert np.isfinite([r["rotation_error_deg"], r["translation_error"], r["icp_rmse"]]).all()
        assert r["gt_translation"] > 0.2 and r["gt_rotation_deg"] > 0.1
    summary = reg.mean_errors(results)
    assert summary["pairs"] == 2 and np.isfinite(summary["rotation_error_deg"])
    # Complete clouds (the same surface in both frames) register almost exactly: this checks
    # the direction of the comparison (frame k -> k+1 against P_{k+1} P_k^-1).
    complete = read_points(root / "complete" / f"tracklet_{k}.pcd")
    frames = [kitti.denormalize(complete, kitti.transform_from_box(c.corners)) for c in cars]
    exact = reg.register_tracklet(frames, poses)
    for r in exact:
        assert r["rotation_error_deg"] < 0.05 and r["translation_error"] < 0.01
