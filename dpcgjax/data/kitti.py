"""PCN's KITTI car format, its normalisation, and a spinning-LiDAR simulator that writes it.

On disk (PCN's ``data/kitti``; ``root`` below is that folder):

* ``cars/frame_<f>_car_<c>.pcd``: the LiDAR points of one car in one frame, sensor frame
  (x forward, y left, z up, metres; the sensor at the origin).
* ``bboxes/frame_<f>_car_<c>.txt``: the car's 3D box, 8 rows ``x y z`` (see `box_corners` for
  the corner order: ``corner[3] - corner[0]`` runs along the car's length, nose-wards).
* ``tracklets/tracklet_<k>.txt``: one car id (``frame_<f>_car_<c>``, no extension) per line,
  the consecutive frames of one car, as PCN's registration test reads them.

`build_kitti` adds what real KITTI lacks, so completion and registration can be scored:

* ``poses/frame_<f>.txt``: per line ``<car id> r00 r01 r02 tx r10 r11 r12 ty r20 r21 r22 tz``,
  the rigid pose (sensor <- car box frame: centred, x forward, z up, metres), row-major 3x4.
* ``complete/tracklet_<k>.pcd``: 16384 surface points of the car in the normalised frame.
* ``KITTI.json``: ``[{taxonomy_id: "kitti-car", taxonomy_name: "Car", test: [car ids]}]``.

Normalisation (PCN's test_kitti.py): centre at the box centre, rotate by the box yaw, divide
by the box length, swap y and z. `denormalize` is its exact inverse. The swap is a
reflection, so the map is not a rotation; both directions apply the same fixed swap.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
from tqdm.auto import tqdm

from dpcgjax.io import read_points, sample_surface, write_points

_SWAP_YZ = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
_CAR_ID = re.compile(r"^frame_(\d+)_car_(\d+)$")

# Velodyne HDL-64E: an upper block of 32 lasers (+2 to -8.33 deg, ~1/3 deg apart) and a lower
# block of 32 (-8.87 to -24.8 deg, ~1/2 deg apart).
HDL64_ELEVATIONS = tuple(
    np.round(
        np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.87, -24.8, 32)]), 4
    ).tolist()
)


@dataclass(frozen=True)
class Lidar:
    """A spinning multi-beam LiDAR at the origin of the sensor frame.

    The HDL-64E spins at 0.08-0.17 deg azimuth steps; the default 0.2 deg gives cars a few
    hundred points at 10-30 m, like the ~440 average of PCN's KITTI cars.
    """

    elevations_deg: tuple[float, ...] = HDL64_ELEVATIONS
    azimuth_res_deg: float = 0.2
    height: float = 1.73  # KITTI's Velodyne mount height: the ground is at z = -height
    max_range: float = 120.0
    range_noise: float = 0.02  # metres, Gaussian along the beam (HDL-64E: < 2 cm)

    def __post_init__(self):
        if not self.elevations_deg or not 0 < self.azimuth_res_deg <= 10:
            raise ValueError("Lidar needs at least one elevation and azimuth_res_deg in (0, 10]")
        if self.max_range <= 0 or self.range_noise < 0:
            raise ValueError("Lidar needs max_range > 0 and range_noise >= 0")


@dataclass(frozen=True)
class KittiTransform:
    """PCN's normalisation of one car: ``p_n = ((p - center) @ R(yaw) / scale) @ SWAP_YZ``."""

    center: tuple[float, float, float]
    yaw: float  # radians, about +z of the sensor frame
    scale: float  # the box length, metres

    @property
    def rotation(self) -> np.ndarray:
        """``[3, 3]``: the yaw rotation about z (sensor <- box frame)."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    @property
    def pose(self) -> np.ndarray:
        """``[4, 4]``: the rigid pose sensor <- car box frame (no scale, no swap)."""
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = self.rotation, self.center
        return out


class KittiCar(NamedTuple):
    name: str  # frame_<f>_car_<c>
    points: np.ndarray  # [K, 3] float32, sensor frame
    corners: np.ndarray  # [8, 3] float64


# ---------------------------------------------------------------------------------------------
# Boxes and the normalisation


def box_corners(
    center: Sequence[float], yaw: float, length: float, width: float, height: float
) -> np.ndarray:
    """The 8 corners ``[8, 3]`` of a box standing on the xy plane, yawed about z.

    Corner order, in the box frame (x forward, y left, z up): bottom face
    0 (-l/2, +w/2), 1 (-l/2, -w/2), 2 (+l/2, -w/2), 3 (+l/2, +w/2), then 4-7 the same on top.
    So ``corner[3] - corner[0]`` is the length vector, as PCN's normalisation reads it.
    """
    hl, hw, hh = length / 2, width / 2, height / 2
    local = np.array(
        [
            [-hl, hw, -hh],
            [-hl, -hw, -hh],
            [hl, -hw, -hh],
            [hl, hw, -hh],
            [-hl, hw, hh],
            [-hl, -hw, hh],
            [hl, -hw, hh],
            [hl, hw, hh],
        ]
    )
    t = KittiTransform(tuple(center), yaw, 1.0)
    return local @ t.rotation.T + np.asarray(center, np.float64)


def transform_from_box(corners: np.ndarray) -> KittiTransform:
    """PCN's centre, yaw and scale of a box ``[8, 3]`` (corner order as in `box_corners`)."""
    corners = np.asarray(corners, np.float64)
    if corners.shape != (8, 3) or not np.isfinite(corners).all():
        raise ValueError(f"a KITTI box is 8 finite corners [8, 3], got shape {list(corners.shape)}")
    center = (corners.min(0) + corners.max(0)) / 2
    d = corners[3] - corners[0]
    yaw = float(np.arctan2(d[1], d[0]))
    scale = float(np.hypot(d[0], d[1]))  # = (box @ R)[3, 0] - (box @ R)[0, 0] in PCN's code
    if scale <= 0:
        raise ValueError(
            "box corners 0 and 3 coincide in xy; expected corner[3] - corner[0] "
            "to be the box's length vector"
        )
    return KittiTransform(tuple(center.tolist()), yaw, scale)


def _points3(points: np.ndarray, who: str) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{who} expects points of shape [N, 3], got {list(points.shape)}")
    return points


def normalize(points: np.ndarray, corners: np.ndarray) -> tuple[np.ndarray, KittiTransform]:
    """PCN's KITTI normalisation: ``((p - center) @ R(yaw) / length) @ SWAP_YZ``.

    Args:
      points: ``[N, 3]`` in the sensor frame.
      corners: ``[8, 3]`` the car's box.

    Returns:
      ``(points_n [N, 3] float32, transform)``: the car with its box centred, nose along +x,
      length 1, up along +y (the PCN/ShapeNet frame), and what undoes it.
    """
    points = _points3(points, "normalize")
    t = transform_from_box(corners)
    return to_box_frame(points, t), t


def to_box_frame(points: np.ndarray, transform: KittiTransform) -> np.ndarray:
    """``[N, 3] float32``: sensor-frame points in the normalised frame of ``transform``.

    The exact inverse of `denormalize`; `normalize` is this with the transform read from a box.
    """
    points = _points3(points, "to_box_frame")
    t = transform
    out = ((points.astype(np.float64) - t.center) @ t.rotation / t.scale) @ _SWAP_YZ
    return out.astype(np.float32)


def denormalize(points_n: np.ndarray, transform: KittiTransform) -> np.ndarray:
    """The inverse of `normalize`: ``(p_n @ SWAP_YZ) * length @ R(yaw)^T + center``, ``[N, 3]``."""
    points_n = _points3(points_n, "denormalize")
    t = transform
    out = (points_n.astype(np.float64) @ _SWAP_YZ) * t.scale @ t.rotation.T + np.asarray(t.center)
    return out.astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Files


def car_id(frame: int, car: int) -> str:
    return f"frame_{frame}_car_{car}"


def parse_car_id(name: str) -> tuple[int, int]:
    """``"frame_12_car_3" -> (12, 3)``."""
    found = _CAR_ID.match(name)
    if not found:
        raise ValueError(f"{name!r} is not a KITTI car id; expected 'frame_<f>_car_<c>'")
    return int(found.group(1)), int(found.group(2))


def write_bbox(path: str | os.PathLike, corners: np.ndarray) -> Path:
    corners = np.asarray(corners, np.float64)
    if corners.shape != (8, 3):
        raise ValueError(f"{path}: a box is [8, 3] corners, got {list(corners.shape)}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, corners, fmt="%.17g")
    return path


def read_bbox(path: str | os.PathLike) -> np.ndarray:
    """``[8, 3] float64`` box corners from ``bboxes/<car id>.txt``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such box file")
    try:
        corners = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise ValueError(f"{path}: not a box file of numbers ({e})") from None
    if corners.shape != (8, 3) or not np.isfinite(corners).all():
        raise ValueError(
            f"{path}: expected 8 rows of 3 finite numbers (box corners), got {list(corners.shape)}"
        )
    return corners


def write_tracklet(path: str | os.PathLike, car_ids: Sequence[str]) -> Path:
    for name in car_ids:
        parse_car_id(name)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{name}\n" for name in car_ids))
    return path


def read_tracklet(path: str | os.PathLike) -> list[str]:
    """The car ids of a tracklet file, one per line, in frame order."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such tracklet file")
    names = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    for no, name in enumerate(names, 1):
        if not _CAR_ID.match(name):
            raise ValueError(
                f"{path}: line {no} is {name!r}; expected a car id 'frame_<f>_car_<c>'"
            )
    if not names:
        raise ValueError(f"{path}: empty tracklet; expected one car id per line")
    return names


def write_poses(path: str | os.PathLike, poses: dict[str, np.ndarray]) -> Path:
    """One line per car: its id and the top 3x4 of its ``[4, 4]`` pose, row-major."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [
        f"{name} " + " ".join(f"{v:.17g}" for v in np.asarray(p)[:3].ravel())
        for name, p in poses.items()
    ]
    path.write_text("".join(f"{ln}\n" for ln in lines))
    return path


def read_poses(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """``{car id: [4, 4] pose}`` from a ``poses/frame_<f>.txt`` file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such pose file")
    out = {}
    for no, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        name, *values = line.split()
        try:
            mat = np.array(values, dtype=np.float64)
        except ValueError:
            mat = np.empty(0)
        if not _CAR_ID.match(name) or mat.size != 12:
            raise ValueError(
                f"{path}: line {no} must be '<frame_f_car_c> r00 r01 r02 tx ... tz' "
                "(a car id and 12 numbers)"
            )
        out[name] = np.vstack([mat.reshape(3, 4), [0.0, 0.0, 0.0, 1.0]])
    return out


def read_car(root: str | os.PathLike, name: str) -> KittiCar:
    """One car: its points (``cars/<name>.pcd``) and box (``bboxes/<name>.txt``)."""
    root = Path(root)
    parse_car_id(name)
    return KittiCar(
        name, read_points(root / "cars" / f"{name}.pcd"), read_bbox(root / "bboxes" / f"{name}.txt")
    )


def iter_tracklets(root: str | os.PathLike) -> Iterator[tuple[int, list[KittiCar]]]:
    """``(k, cars of tracklet k in frame order)`` for every ``tracklets/tracklet_<k>.txt``."""
    root = Path(root)
    folder = root / "tracklets"
    if not folder.is_dir():
        raise FileNotFoundError(
            f"{folder}: no tracklets folder; expected PCN's KITTI layout under {root}"
        )
    files = sorted(
        folder.glob("tracklet_*.txt"), key=lambda p: int(re.sub(r"\D", "", p.stem) or -1)
    )
    for path in files:
        yield int(path.stem.split("_")[1]), [read_car(root, n) for n in read_tracklet(path)]


# ---------------------------------------------------------------------------------------------
# LiDAR simulation


def canonical_car(mesh):
    """A copy of a car mesh in PCN's normalised frame: box centred at 0, length (x) 1.

    The mesh must already be in the PCN/ShapeNet frame (+y up, nose at +x), as
    `dpcgjax.data.synthetic.make_mesh("car", rng)` returns it.
    """
    lo, hi = mesh.bounds
    out = mesh.copy()
    out.apply_translation(-(lo + hi) / 2)
    out.apply_scale(1.0 / (hi[0] - lo[0]))
    return out


def place(mesh, pose: KittiTransform):
    """The canonical car ``mesh`` put into the sensor frame by ``pose`` (`denormalize` of it)."""
    out = mesh.copy()
    out.vertices = denormalize(np.asarray(mesh.vertices), pose).astype(np.float64)
    out.invert()  # the y/z swap is a mirror: flip the winding so normals face outwards again
    return out


def box_of(mesh, pose: KittiTransform) -> np.ndarray:
    """The ``[8, 3]`` box of a canonical car ``mesh`` placed by ``pose`` (tight on the mesh)."""
    ext = mesh.extents * pose.scale  # canonical (length, height, width)
    return box_corners(pose.center, pose.yaw, ext[0], ext[2], ext[1])


def lidar_rays(lidar: Lidar, phase_deg: float = 0.0) -> np.ndarray:
    """Unit beam directions ``[E * A, 3]`` of one sweep (E elevations x A azimuths)."""
    az = np.deg2rad(np.arange(0.0, 360.0, lidar.azimuth_res_deg) + phase_deg)
    el = np.deg2rad(np.asarray(lidar.elevations_deg))
    ca, sa = np.cos(az)[None, :], np.sin(az)[None, :]
    ce, se = np.cos(el)[:, None], np.sin(el)[:, None]
    return np.stack(np.broadcast_arrays(ce * ca, ce * sa, se + 0 * ca), axis=-1).reshape(-1, 3)


def _facing_rays(
    directions: np.ndarray, boxes: Sequence[np.ndarray], margin_deg: float = 1.0
) -> np.ndarray:
    """Which beams can reach any box: the azimuth window of each box, plus a margin."""
    az = np.arctan2(directions[:, 1], directions[:, 0])
    keep = np.zeros(len(directions), bool)
    for corners in boxes:
        centre = np.arctan2(*corners[:, :2].mean(0)[::-1])
        spread = np.abs(
            np.angle(np.exp(1j * (np.arctan2(corners[:, 1], corners[:, 0]) - centre)))
        ).max()
        keep |= np.abs(np.angle(np.exp(1j * (az - centre)))) <= spread + np.deg2rad(margin_deg)
    return keep


def simulate_frame(
    meshes: Sequence,
    poses: Sequence[KittiTransform],
    lidar: Lidar = Lidar(),
    rng: np.random.Generator | None = None,
) -> list[np.ndarray]:
    """One LiDAR sweep of several cars (they occlude each other); the first hit of each beam.

    Args:
      meshes: canonical car meshes (see `canonical_car`).
      poses: where each car stands in the sensor frame.
      lidar: the sensor.
      rng: draws the sweep's azimuth phase and the range noise (default: seed 0).

    Returns:
      Per car, its hit points ``[K_i, 3] float32`` in the sensor frame (K_i may be 0).
    """
    import trimesh

    from dpcgjax.data.partials import ray_intersector

    if len(meshes) != len(poses) or not meshes:
        raise ValueError(
            f"simulate_frame needs one pose per mesh, got {len(meshes)} meshes and "
            f"{len(poses)} poses"
        )
    rng = np.random.default_rng(0) if rng is None else rng
    placed = [place(m, p) for m, p in zip(meshes, poses)]
    scene = trimesh.util.concatenate(placed)
    owner = np.repeat(np.arange(len(placed)), [len(m.faces) for m in placed])
    directions = lidar_rays(lidar, rng.uniform(0.0, lidar.azimuth_res_deg))
    directions = directions[_facing_rays(directions, [box_of(m, p) for m, p in zip(meshes, poses)])]
    origins = np.zeros_like(directions)
    locations, ray, tri = ray_intersector(scene).intersects_location(
        origins, directions, multiple_hits=False
    )
    dist = np.linalg.norm(locations, axis=1)
    if lidar.range_noise > 0:
        dist = dist + rng.normal(0.0, lidar.range_noise, size=dist.shape)
    points = directions[ray] * dist[:, None]
    ok = (dist > 0) & (dist <= lidar.max_range)
    return [points[ok & (owner[tri] == i)].astype(np.float32) for i in range(len(placed))]


def simulate_scan(
    mesh, pose: KittiTransform, lidar: Lidar = Lidar(), rng: np.random.Generator | None = None
) -> np.ndarray:
    """The LiDAR points ``[K, 3] float32`` (sensor frame) of one canonical car placed at
    ``pose``."""
    return simulate_frame([mesh], [pose], lidar, rng)[0]


def lidar_partial(
    mesh,
    rng: np.random.Generator,
    size_m: float,
    lidar: Lidar = Lidar(),
    distance: tuple[float, float] = (2.0, 6.0),
    min_points: int = 24,
    tries: int = 10,
) -> np.ndarray:
    """A sparse LiDAR-like partial of an object mesh, in the mesh's own frame: ``[K, 3] float32``.

    The object (a normalised mesh in the PCN frame, +y up) is scaled so its longest side is
    ``size_m`` metres, stood on the ground at a random azimuth and yaw, ``distance`` times its
    size from the sensor (a range where a KITTI car gets a few hundred points), and swept once
    (`simulate_scan`). The hits come back in the mesh's frame: scan lines, one side only, the
    top seen from above when the object is small and close. A draw with fewer than
    ``min_points`` hits is redrawn, at most ``tries`` times.
    """
    if size_m <= 0 or not 0 < distance[0] <= distance[1] or min_points < 1 or tries < 1:
        raise ValueError(
            "lidar_partial needs size_m > 0, 0 < distance[0] <= distance[1], "
            "min_points >= 1 and tries >= 1"
        )
    height = float(mesh.extents[1]) * size_m
    for _ in range(tries):
        d = size_m * rng.uniform(*distance)
        az, yaw = rng.uniform(-np.pi, np.pi, size=2)
        centre = (d * np.cos(az), d * np.sin(az), -lidar.height + height / 2)
        pose = KittiTransform(centre, float(yaw), float(size_m))
        scan = simulate_scan(mesh, pose, lidar, rng)
        if len(scan) >= min_points:
            return to_box_frame(scan, pose)
    raise ValueError(
        f"lidar_partial: fewer than {min_points} hits in {tries} draws; the mesh is "
        "too small or thin at this size and distance"
    )


# ---------------------------------------------------------------------------------------------
# A driving scene in KITTI's format

_LANES = (-7.0, -3.5, 3.5, 7.0)  # lateral offsets (m) from the ego lane; + is left
_FRAME_DT = 0.1  # s, KITTI's 10 Hz


def _road_pose(s: float, d: float, direction: int, radius: float) -> tuple[float, float, float]:
    """(x, y, yaw) at arc length ``s`` and lateral offset ``d`` of a road through the origin
    heading +x and curving with signed ``radius`` (inf: straight)."""
    if np.isinf(radius):
        x, y, heading = s, 0.0, 0.0
    else:
        heading = s / radius
        x, y = radius * np.sin(heading), radius * (1 - np.cos(heading))
    x, y = x - d * np.sin(heading), y + d * np.cos(heading)
    return float(x), float(y), float(heading + (0.0 if direction > 0 else np.pi))


def _plan_tracks(n_tracklets: int, n_frames: int, rng: np.random.Generator):
    """Per tracklet (lane offset, direction, start s, speed); cars keep their lane and never
    come within 8 m of the sensor or of each other."""
    speeds = {d: rng.uniform(4.0, 12.0) for d in _LANES}  # one speed per lane keeps the gaps
    tracks = []
    for k in range(n_tracklets):
        d = _LANES[k % len(_LANES)]
        direction = 1 if d < 0 else -1  # right-hand traffic; oncoming on the left
        step = direction * speeds[d] * _FRAME_DT
        for _ in range(200):
            s0 = rng.choice([-1, 1]) * rng.uniform(10.0, 35.0)
            s = s0 + step * np.arange(n_frames)
            others = [t[2] for t in tracks if t[0] == d]
            if (
                np.abs(s).min() >= 8.0
                and np.abs(s).max() <= 60.0
                and all(abs(s0 - o) >= 8.0 for o in others)
            ):
                tracks.append((d, direction, s0, step))
                break
        else:
            raise ValueError(
                f"cannot place {n_tracklets} tracklets of {n_frames} frames on "
                f"{len(_LANES)} lanes; use fewer tracklets or frames"
            )
    return tracks


def build_kitti(
    out_dir: str | os.PathLike,
    n_tracklets: int,
    frames_per_tracklet: int,
    seed: int = 0,
    lidar: Lidar = Lidar(),
    min_points: int = 10,
    progress: bool = True,
) -> dict:
    """Writes a KITTI-format car set of synthetic cars driving past a spinning LiDAR.

    Every tracklet is one car (`synthetic.make_mesh("car")` scaled to 3.8-4.8 m) driving along
    its lane of a gently curved road for ``frames_per_tracklet`` frames at 10 Hz; all cars share
    the frames and occlude each other. A car with fewer than ``min_points`` hits in a frame is
    left out of that frame (its tracklet skips it), as KITTI leaves out unseen cars.

    Args:
      out_dir: the ``kitti`` folder to write (``cars/ bboxes/ tracklets/ poses/ complete/``).
      n_tracklets: cars (tracklets).
      frames_per_tracklet: frames.
      seed: everything (meshes, road, phases, noise) follows from it.
      lidar: the sensor.
      min_points: fewest points a written car has.
      progress: a tqdm bar over frames.

    Returns:
      ``{"cars": n car files, "points_mean", "points_min", "points_max", "tracklets": n}``.
    """
    from dpcgjax.data.synthetic import make_mesh

    if n_tracklets < 1 or frames_per_tracklet < 1 or min_points < 1:
        raise ValueError("build_kitti needs n_tracklets, frames_per_tracklet and min_points >= 1")
    out = Path(out_dir)
    rng = np.random.default_rng(seed)
    meshes = [canonical_car(make_mesh("car", rng)) for _ in range(n_tracklets)]
    lengths = rng.uniform(3.8, 4.8, size=n_tracklets)
    radius = rng.choice([np.inf, 1.0]) * rng.choice([-1, 1]) * rng.uniform(60.0, 200.0)
    tracks = _plan_tracks(n_tracklets, frames_per_tracklet, rng)
    members: list[list[str]] = [[] for _ in range(n_tracklets)]
    counts = []
    for f in tqdm(range(frames_per_tracklet), desc="kitti frames", disable=not progress):
        poses = []
        for k, (d, direction, s0, step) in enumerate(tracks):
            x, y, yaw = _road_pose(s0 + step * f, d, direction, radius)
            h = meshes[k].extents[1] * lengths[k]
            poses.append(KittiTransform((x, y, -lidar.height + h / 2), yaw, float(lengths[k])))
        scans = simulate_frame(meshes, poses, lidar, rng)
        frame_poses = {}
        for k, (scan, pose) in enumerate(zip(scans, poses)):
            if len(scan) < min_points:
                continue
            name = car_id(f, k)
            write_points(out / "cars" / f"{name}.pcd", scan)
            write_bbox(out / "bboxes" / f"{name}.txt", box_of(meshes[k], pose))
            frame_poses[name] = pose.pose
            members[k].append(name)
            counts.append(len(scan))
        write_poses(out / "poses" / f"frame_{f}.txt", frame_poses)
    for k, names in enumerate(members):
        if names:
            write_tracklet(out / "tracklets" / f"tracklet_{k}.txt", names)
            gt = sample_surface(meshes[k].vertices, meshes[k].faces, 16384, seed=seed * 1000 + k)
            write_points(out / "complete" / f"tracklet_{k}.pcd", gt)
    if not counts:
        raise ValueError(f"{out}: no car got {min_points} LiDAR points; nothing was written")
    names = [n for m in members for n in m]
    (out / "KITTI.json").write_text(
        json.dumps(
            [
                {
                    "taxonomy_id": "kitti-car",
                    "taxonomy_name": "Car",
                    "train": [],
                    "val": [],
                    "test": names,
                }
            ],
            indent=1,
        )
    )
    return {
        "cars": len(counts),
        "points_mean": float(np.mean(counts)),
        "points_min": int(min(counts)),
        "points_max": int(max(counts)),
        "tracklets": sum(bool(m) for m in members),
    }
