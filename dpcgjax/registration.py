"""Registration of consecutive KITTI car scans (paper IV-C, Table IV) and its errors (eqs. 9-10).

The paper's protocol (PCN's): align the centroids of two consecutive frames of one car, run
point-to-point ICP, and compare the estimated rigid motion with the ground truth, once on the
partial LiDAR scans and once on their completions (put back into the sensor frame).

Conventions: a transform ``(R [3, 3], t [3])`` maps points ``p [N, 3]`` to ``p @ R.T + t``; a
pose ``[4, 4]`` is the same map in homogeneous form. Quaternions are ``(w, x, y, z)``, unit.

Ground truth between frames: `dpcgjax.data.kitti` stores per car and frame the pose
``P_k`` (sensor frame k <- car box frame). A point fixed on the car is ``P_k c`` in frame k and
``P_{k+1} c`` in frame k+1, so the motion that maps frame k's car onto frame k+1's is
``P_{k+1} P_k^{-1}`` (`relative_transform`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from dpcgjax.data import kitti

# ---------------------------------------------------------------------------------------------
# Input checks


def _cloud(points: np.ndarray, who: str, min_points: int = 3) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{who} must be a point cloud of shape [N, 3], got {list(points.shape)}")
    if len(points) < min_points:
        raise ValueError(f"{who} has {len(points)} points; ICP needs at least {min_points}")
    if not np.isfinite(points).all():
        raise ValueError(f"{who} contains NaN or inf coordinates")
    return points


def _rotation(R: np.ndarray, who: str, atol: float = 1e-4) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"{who} must be a rotation matrix [..., 3, 3], got shape {list(R.shape)}")
    eye = np.broadcast_to(np.eye(3), R.shape)
    if (
        not np.isfinite(R).all()
        or not np.allclose(R @ np.swapaxes(R, -1, -2), eye, atol=atol)
        or not np.allclose(np.linalg.det(R), 1.0, atol=atol)
    ):
        raise ValueError(f"{who} is not a rotation (expected R R^T = I and det R = +1)")
    return R


def _pose(pose: np.ndarray, who: str) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    if (
        pose.shape != (4, 4)
        or not np.isfinite(pose).all()
        or not np.allclose(pose[3], [0, 0, 0, 1])
    ):
        raise ValueError(
            f"{who} must be a finite rigid pose [4, 4] with last row (0, 0, 0, 1), "
            f"got shape {list(pose.shape)}"
        )
    _rotation(pose[:3, :3], f"{who}[:3, :3]")
    return pose


# ---------------------------------------------------------------------------------------------
# Rigid transforms


def to_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``(R [3, 3], t [3]) -> [4, 4]`` homogeneous transform."""
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, t
    return out


def relative_transform(pose_k: np.ndarray, pose_next: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ground-truth motion from frame k to frame k+1 of one car.

    Args:
      pose_k, pose_next: ``[4, 4]`` poses (sensor frame <- car box frame) of the car in the
        two frames, as `dpcgjax.data.kitti.read_poses` returns them.

    Returns:
      ``(R [3, 3], t [3])`` of ``P_{k+1} P_k^{-1}``: car points in frame k's sensor frame,
      mapped by ``p @ R.T + t``, land on the same car points in frame k+1's.
    """
    rel = _pose(pose_next, "pose_next") @ np.linalg.inv(_pose(pose_k, "pose_k"))
    return rel[:3, :3], rel[:3, 3]


def kabsch(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid transform between paired points (Kabsch/Umeyama, no scale).

    Minimises ``sum_i |R s_i + t - y_i|^2``. With
    ``H = sum (s_i - s_bar)(y_i - y_bar)^T = U S V^T``,
    ``R = V diag(1, 1, d) U^T`` where ``d = sign det(V U^T)`` keeps R a rotation (never a
    reflection), and ``t = y_bar - R s_bar``.

    Args:
      source, target: ``[N, 3]`` paired points (row i of one matches row i of the other).

    Returns:
      ``(R [3, 3], t [3])``.
    """
    cs, ct = source.mean(0), target.mean(0)
    h = (source - cs).T @ (target - ct)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    R = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return R, ct - R @ cs


def icp(
    source: np.ndarray,
    target: np.ndarray,
    *,
    iters: int = 50,
    tol: float = 1e-6,
    init: np.ndarray | None = None,
    centroid_align: bool = True,
    max_dist: float | None = None,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Point-to-point ICP (Besl & McKay), after the paper's centroid alignment.

    Each iteration pairs every moved source point with its nearest target point (cKDTree)
    and solves for the whole transform from the original source with `kabsch`, so the
    estimate never accumulates composition round-off.

    Args:
      source: ``[N, 3]`` the cloud to move (frame k).
      target: ``[M, 3]`` the cloud to reach (frame k+1).
      iters: most iterations.
      tol: stop when the RMS pair distance changes by less than this (same units as points).
      init: ``[4, 4]`` initial transform, applied before the centroid alignment.
      centroid_align: start by translating the (initialised) source centroid onto the
        target's, as the paper does.
      max_dist: trimmed ICP: drop pairs farther apart than this (None: keep all, plain ICP).

    Returns:
      ``(R [3, 3], t [3], info)`` with ``target ~ source @ R.T + t``; ``info`` holds
      ``iters`` (run), ``converged`` (tol reached), ``rmse`` (final, over the kept pairs),
      ``inliers`` (kept pairs in the last iteration) and ``history`` (RMSE per iteration).

    Raises:
      ValueError: clouds not ``[N, 3]`` finite with N >= 3, bad ``iters``/``tol``/``max_dist``/
        ``init``, or fewer than 3 pairs within ``max_dist``.
    """
    source = _cloud(source, "icp source")
    target = _cloud(target, "icp target")
    if int(iters) != iters or iters < 1:
        raise ValueError(f"icp iters must be a positive integer, got {iters!r}")
    if not tol >= 0:
        raise ValueError(f"icp tol must be >= 0, got {tol!r}")
    if max_dist is not None and not max_dist > 0:
        raise ValueError(f"icp max_dist must be positive or None, got {max_dist!r}")
    T = np.eye(4) if init is None else _pose(init, "icp init").copy()
    if centroid_align:
        T[:3, 3] += target.mean(0) - (source @ T[:3, :3].T + T[:3, 3]).mean(0)
    R, t = T[:3, :3], T[:3, 3]
    tree = cKDTree(target)
    history: list[float] = []
    converged = False
    for _ in range(int(iters)):
        dist, idx = tree.query(source @ R.T + t)
        keep = np.ones(len(dist), bool) if max_dist is None else dist <= max_dist
        if keep.sum() < 3:
            raise ValueError(
                f"icp: only {int(keep.sum())} pairs lie within max_dist={max_dist}; "
                "raise max_dist (or pass None) or give a closer init"
            )
        history.append(float(np.sqrt(np.mean(dist[keep] ** 2))))
        R, t = kabsch(source[keep], target[idx[keep]])
        if len(history) > 1 and abs(history[-2] - history[-1]) < tol:
            converged = True
            break
    dist, _ = tree.query(source @ R.T + t)
    keep = np.ones(len(dist), bool) if max_dist is None else dist <= max_dist
    info = {
        "iters": len(history),
        "converged": converged,
        "rmse": float(np.sqrt(np.mean(dist[keep] ** 2))),
        "inliers": int(keep.sum()),
        "history": history,
    }
    return R, t, info


# ---------------------------------------------------------------------------------------------
# Quaternions and the errors of eqs. 9-10


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` -> unit quaternions ``[..., 4]`` ``(w, x, y, z)``, w >= 0.

    Shepperd's method: build the quaternion from the largest of ``w, x, y, z`` (read off
    the diagonal), which keeps the division well conditioned for every rotation.
    """
    R = _rotation(R, "matrix_to_quat R")
    m = R.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    # 4 q_i^2 for i = w, x, y, z, from the diagonal
    sq = np.stack(
        [1 + tr, 1 + 2 * m[:, 0, 0] - tr, 1 + 2 * m[:, 1, 1] - tr, 1 + 2 * m[:, 2, 2] - tr], -1
    )
    a, b, c = (
        m[:, 2, 1] - m[:, 1, 2],
        m[:, 0, 2] - m[:, 2, 0],
        m[:, 1, 0] - m[:, 0, 1],
    )  # 4 w (x, y, z)
    d, e, f = (
        m[:, 0, 1] + m[:, 1, 0],
        m[:, 0, 2] + m[:, 2, 0],
        m[:, 1, 2] + m[:, 2, 1],
    )  # 4 (xy, xz, yz)
    # candidate i is 4 q_i q, exact whenever q_i != 0; the largest q_i is the best conditioned
    cands = np.stack(
        [
            np.stack([sq[:, 0], a, b, c], -1),
            np.stack([a, sq[:, 1], d, e], -1),
            np.stack([b, d, sq[:, 2], f], -1),
            np.stack([c, e, f, sq[:, 3]], -1),
        ],
        1,
    )
    q = cands[np.arange(len(m)), sq.argmax(-1)]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)  # q and -q are one rotation; pick w >= 0
    return (q / np.linalg.norm(q, axis=-1, keepdims=True)).reshape(*R.shape[:-2], 4)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternions ``[..., 4]`` ``(w, x, y, z)`` (normalised here) -> rotations ``[..., 3, 3]``."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,) or not np.isfinite(q).all():
        raise ValueError(
            f"quat_to_matrix expects finite quaternions [..., 4] (w, x, y, z), got {list(q.shape)}"
        )
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ValueError(
            "quat_to_matrix got a zero quaternion; a rotation needs a non-zero (w, x, y, z)"
        )
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.moveaxis(np.array(rows), (0, 1), (-2, -1))


def rotation_error_trace(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """The angle of ``R1 R2^T`` in degrees: ``degrees(arccos((trace(R1 R2^T) - 1) / 2))``.

    This is the figure we report as the paper's rotation error (Table IV). ``R1, R2``:
    ``[..., 3, 3]``; returns ``[...]`` in [0, 180].
    """
    R1, R2 = _rotation(R1, "R1"), _rotation(R2, "R2")
    cos = (np.trace(R1 @ np.swapaxes(R2, -1, -2), axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def rotation_error_quat(
    q_est: np.ndarray, q_gt: np.ndarray, *, as_printed: bool = False
) -> np.ndarray:
    """Eq. 9, the rotation error from unit quaternions ``p, q`` ``[..., 4]``, in degrees.

    The paper prints ``R_e = 2 cos^-1(2 <p, q>^2 - 1)``. The angle between the two rotations
    is ``cos^-1(2 <p, q>^2 - 1) = 2 cos^-1(|<p, q>|)``; the printed formula is twice that
    (it merges the two forms). We report the standard angle, which equals
    `rotation_error_trace` of the matrices; ``as_printed=True`` gives the formula as printed.
    """
    p, q = np.asarray(q_est, np.float64), np.asarray(q_gt, np.float64)
    if p.shape[-1:] != (4,) or q.shape[-1:] != (4,):
        raise ValueError(
            f"rotation_error_quat expects quaternions [..., 4], got {list(p.shape)} and "
            f"{list(q.shape)}"
        )
    dot = np.sum(
        p
        / np.linalg.norm(p, axis=-1, keepdims=True)
        * q
        / np.linalg.norm(q, axis=-1, keepdims=True),
        -1,
    )
    angle = np.degrees(np.arccos(np.clip(2 * dot**2 - 1, -1.0, 1.0)))
    return 2 * angle if as_printed else angle


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """The reported rotation error (eq. 9 as the standard angle), degrees:
    `rotation_error_trace`."""
    return rotation_error_trace(R_est, R_gt)


def translation_error(t_est: np.ndarray, t_gt: np.ndarray) -> np.ndarray:
    """Eq. 10: ``T_e = |t_est - t_gt|_2``, for ``[..., 3]`` translations; returns ``[...]``."""
    t_est, t_gt = np.asarray(t_est, np.float64), np.asarray(t_gt, np.float64)
    if t_est.shape[-1:] != (3,) or t_gt.shape[-1:] != (3,):
        raise ValueError(
            f"translation_error expects translations [..., 3], got {list(t_est.shape)} and "
            f"{list(t_gt.shape)}"
        )
    return np.linalg.norm(t_est - t_gt, axis=-1)


# ---------------------------------------------------------------------------------------------
# Tracklets


def tracklet_poses(root: str | os.PathLike, names: Sequence[str]) -> list[np.ndarray]:
    """The ground-truth poses ``[4, 4]`` of the cars ``names`` (``frame_<f>_car_<c>``) from
    ``root/poses/frame_<f>.txt`` (written by `dpcgjax.data.kitti.build_kitti`)."""
    root = Path(root)
    cache: dict[int, dict[str, np.ndarray]] = {}
    out = []
    for name in names:
        frame, _ = kitti.parse_car_id(name)
        if frame not in cache:
            cache[frame] = kitti.read_poses(root / "poses" / f"frame_{frame}.txt")
        if name not in cache[frame]:
            raise ValueError(f"{root / 'poses' / f'frame_{frame}.txt'} has no pose for {name}")
        out.append(cache[frame][name])
    return out


def register_tracklet(
    frames: Sequence[np.ndarray], gt_poses: Sequence[np.ndarray], **icp_kwargs
) -> list[dict]:
    """ICP between each consecutive pair of one car's frames, scored against the ground truth.

    Args:
      frames: ``K >= 2`` clouds ``[N_k, 3]`` of one car in frame order, each in its own
        frame's sensor coordinates (partial scans, or completions put back with
        `dpcgjax.data.kitti.denormalize`).
      gt_poses: ``K`` poses ``[4, 4]`` (sensor <- car box) of the car in those frames.
      **icp_kwargs: passed to `icp` (``iters``, ``tol``, ``max_dist``, ...).

    Returns:
      One dict per pair k -> k+1: ``pair`` (k, k+1), ``rotation_error_deg`` (eq. 9, standard
      angle), ``translation_error`` (eq. 10, sensor units), ``R``, ``t`` (ICP), ``R_gt``,
      ``t_gt`` (`relative_transform`), ``gt_rotation_deg`` and ``gt_translation`` (how far the
      car moved), ``icp_iters``, ``icp_rmse``.
    """
    if len(frames) != len(gt_poses):
        raise ValueError(
            f"register_tracklet needs one pose per frame, got {len(frames)} frames and "
            f"{len(gt_poses)} poses"
        )
    if len(frames) < 2:
        raise ValueError(f"register_tracklet needs at least 2 frames, got {len(frames)}")
    results = []
    for k in range(len(frames) - 1):
        R_gt, t_gt = relative_transform(gt_poses[k], gt_poses[k + 1])
        R, t, info = icp(
            _cloud(frames[k], f"frame {k}"), _cloud(frames[k + 1], f"frame {k + 1}"), **icp_kwargs
        )
        results.append(
            {
                "pair": (k, k + 1),
                "rotation_error_deg": float(rotation_error_deg(R, R_gt)),
                "translation_error": float(translation_error(t, t_gt)),
                "R": R,
                "t": t,
                "R_gt": R_gt,
                "t_gt": t_gt,
                "gt_rotation_deg": float(rotation_error_deg(R_gt, np.eye(3))),
                "gt_translation": float(np.linalg.norm(t_gt)),
                "icp_iters": info["iters"],
                "icp_rmse": info["rmse"],
            }
        )
    return results


def mean_errors(results: Sequence[dict]) -> dict[str, float]:
    """Table IV's means over pairs: ``{"rotation_error_deg", "translation_error", "pairs"}``."""
    if not results:
        raise ValueError("mean_errors needs at least one registered pair")
    return {
        "rotation_error_deg": float(np.mean([r["rotation_error_deg"] for r in results])),
        "translation_error": float(np.mean([r["translation_error"] for r in results])),
        "pairs": len(results),
    }
