"""Partial inputs: depth back-projection (paper IV-A1, as PCN renders them) and masking (IV-B).

Depth partials: a pinhole camera on a sphere around the object looks at its centre, a depth
image is rendered by ray casting (first hit only), and its pixels are back-projected into object
coordinates. Only what the camera sees survives, so the size varies per view (~1100 in PCN).

Masking: remove the `round(ratio * N)` ground-truth points nearest a random point of the cloud
(the paper's masking test), or nearest a random viewpoint on the unit sphere (PF-Net / PoinTr).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

# PCN renders 160 x 120 depth images with a focal length of 100 px (a 77.3 degree horizontal
# field of view). The camera distance is set so the mean partial size matches PCN's ~1100.
WIDTH, HEIGHT = 160, 120
FOV_DEG = float(np.degrees(2 * np.arctan(80 / 100)))
DISTANCE = 1.85  # mean partial size ~1130 points over the 8 categories (PCN: ~1100)
N_VIEWS = 8


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera in object coordinates (OpenCV axes: x right, y down, z forward).

    Attributes:
      position: [3] camera centre.
      rotation: [3, 3] world-from-camera rotation; its columns are right, down, forward.
      width, height: image size in pixels.
      focal: focal length in pixels (square pixels, principal point at the image centre).
    """

    position: np.ndarray
    rotation: np.ndarray
    width: int = WIDTH
    height: int = HEIGHT
    focal: float = 100.0

    def ray_directions(self) -> np.ndarray:
        """[H * W, 3] unit world directions through the pixel centres, row-major."""
        v, u = np.mgrid[0 : self.height, 0 : self.width]
        cam = np.stack(
            [
                (u + 0.5 - self.width / 2) / self.focal,
                (v + 0.5 - self.height / 2) / self.focal,
                np.ones_like(u, dtype=float),
            ],
            -1,
        ).reshape(-1, 3)
        world = cam @ self.rotation.T
        return world / np.linalg.norm(world, axis=1, keepdims=True)


def look_at(
    position: np.ndarray,
    target: np.ndarray | None = None,
    width: int = WIDTH,
    height: int = HEIGHT,
    fov_deg: float = FOV_DEG,
) -> Camera:
    """An upright camera (+y up in the image where possible) at `position` looking at `target`."""
    position = np.asarray(position, float)
    target = np.zeros(3) if target is None else np.asarray(target, float)
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive, got width={width}, height={height}")
    if not 0.0 < fov_deg < 180.0:
        raise ValueError(f"fov_deg must lie in (0, 180) degrees, got {fov_deg}")
    forward = target - position
    if np.linalg.norm(forward) == 0:
        raise ValueError("the camera position coincides with its target")
    forward /= np.linalg.norm(forward)
    up = np.array([0.0, 1.0, 0.0]) if abs(forward[1]) < 0.999 else np.array([0.0, 0.0, 1.0])
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    focal = (width / 2) / np.tan(np.radians(fov_deg) / 2)
    return Camera(position, np.stack([right, down, forward], 1), width, height, float(focal))


def random_direction(rng: np.random.Generator) -> np.ndarray:
    """[3] unit vector, uniform on the sphere."""
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def random_camera(
    rng: np.random.Generator,
    width: int = WIDTH,
    height: int = HEIGHT,
    fov_deg: float = FOV_DEG,
    distance: float = DISTANCE,
) -> Camera:
    """A camera at a uniformly random viewpoint at `distance` from the origin, looking at it."""
    if distance <= 0:
        raise ValueError(f"distance must be positive, got {distance}")
    return look_at(distance * random_direction(rng), None, width, height, fov_deg)


def ray_intersector(mesh: trimesh.Trimesh):
    """Embree's ray intersector when embreex loads, else trimesh's pure-numpy one.

    Both answer ``intersects_id`` / ``intersects_location`` alike; Embree is the fast one.
    """
    try:
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        return RayMeshIntersector(mesh)
    except Exception:  # embreex missing or broken: fall back to the pure-numpy intersector
        from trimesh.ray.ray_triangle import RayMeshIntersector

        return RayMeshIntersector(mesh)


def render_depth(mesh: trimesh.Trimesh, camera: Camera, intersector=None) -> np.ndarray:
    """Render a z-depth image [H, W] float32 by ray casting (first hit); 0 where nothing is hit."""
    dirs = camera.ray_directions()
    origins = np.broadcast_to(camera.position, dirs.shape).copy()
    intersector = ray_intersector(mesh) if intersector is None else intersector
    _, ray_idx, hits = intersector.intersects_id(
        origins, dirs, multiple_hits=False, return_locations=True
    )
    depth = np.zeros(camera.height * camera.width)
    depth[ray_idx] = (hits - camera.position) @ camera.rotation[:, 2]
    return depth.reshape(camera.height, camera.width).astype(np.float32)


def backproject(depth: np.ndarray, camera: Camera) -> np.ndarray:
    """Back-project the non-zero pixels of a z-depth image into object coordinates,
    [K, 3] float32."""
    depth = np.asarray(depth)
    if depth.shape != (camera.height, camera.width):
        raise ValueError(
            f"depth image has shape {depth.shape}; the camera expects "
            f"{(camera.height, camera.width)}"
        )
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(float)
    cam = np.stack(
        [
            (u + 0.5 - camera.width / 2) / camera.focal * z,
            (v + 0.5 - camera.height / 2) / camera.focal * z,
            z,
        ],
        -1,
    )
    return (camera.position + cam @ camera.rotation.T).astype(np.float32)


def view_partial(mesh: trimesh.Trimesh, camera: Camera, intersector=None) -> np.ndarray:
    """The partial cloud `camera` sees: render its depth image and back-project it,
    [K, 3] float32."""
    return backproject(render_depth(mesh, camera, intersector), camera)


def depth_partial(
    mesh: trimesh.Trimesh,
    rng: np.random.Generator,
    width: int = WIDTH,
    height: int = HEIGHT,
    fov_deg: float = FOV_DEG,
    distance: float = DISTANCE,
    intersector=None,
) -> np.ndarray:
    """One depth back-projection from a random viewpoint (paper IV-A1), [K, 3] float32, K varies.

    Equivalent to `view_partial(mesh, random_camera(rng, width, height, fov_deg, distance))`.
    """
    camera = random_camera(rng, width, height, fov_deg, distance)
    points = view_partial(mesh, camera, intersector)
    if len(points) == 0:
        raise ValueError(
            f"the camera at {camera.position} sees nothing; is the mesh normalised to "
            "[-0.5, 0.5]^3?"
        )
    return points


def depth_views(
    mesh: trimesh.Trimesh,
    n_views: int = N_VIEWS,
    rng: np.random.Generator | None = None,
    **camera_kwargs,
) -> list[np.ndarray]:
    """`n_views` depth partials from independent random viewpoints (PCN renders 8 per model)."""
    if n_views < 1:
        raise ValueError(f"n_views must be at least 1, got {n_views}")
    rng = np.random.default_rng() if rng is None else rng
    intersector = ray_intersector(mesh)
    return [
        depth_partial(mesh, rng, intersector=intersector, **camera_kwargs) for _ in range(n_views)
    ]


# ----------------------------------------------------------------------------------------------
# Masking (paper IV-B) and viewpoint cropping (PF-Net / PoinTr).
# ----------------------------------------------------------------------------------------------


def _n_removed(n: int, ratio: float) -> int:
    if not 0.0 <= ratio < 1.0:
        raise ValueError(
            f"ratio is the fraction of points to remove and must lie in [0, 1), got {ratio}"
        )
    k = int(round(ratio * n))
    if k >= n:
        raise ValueError(
            f"removing {k} of {n} points leaves nothing; use a smaller ratio than {ratio}"
        )
    return k


def _as_cloud(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(
            f"expected a non-empty point cloud of shape [N, 3], got shape {points.shape}"
        )
    return points


def remove_nearest(points: np.ndarray, center: np.ndarray, k: int) -> np.ndarray:
    """Drop the `k` points of `points` [N, 3] nearest to `center` [3]; [N - k, 3], order kept."""
    points = _as_cloud(points)
    d2 = np.sum((points.astype(np.float64) - np.asarray(center, np.float64)) ** 2, axis=1)
    keep = np.ones(len(points), bool)
    if k > 0:
        keep[np.argpartition(d2, k - 1)[:k]] = False
    return points[keep]


def mask_partial(complete: np.ndarray, ratio: float, rng: np.random.Generator) -> np.ndarray:
    """The paper's masking test: remove the round(ratio * N) points nearest a random point of the
    cloud.

    Args:
      complete: [N, 3] ground truth.
      ratio: fraction removed, in [0, 1) (the paper uses 0.3, 0.5, 0.6, 0.8).
      rng: picks the centre point.

    Returns:
      [N - round(ratio * N), 3], the kept points in their original order.
    """
    complete = _as_cloud(complete)
    k = _n_removed(len(complete), ratio)
    return remove_nearest(complete, complete[rng.integers(len(complete))], k)


def viewpoint_crop(
    complete: np.ndarray,
    ratio: float,
    rng: np.random.Generator,
    viewpoint: np.ndarray | None = None,
) -> np.ndarray:
    """PF-Net / PoinTr cropping: remove the round(ratio * N) points nearest a viewpoint.

    Args:
      complete: [N, 3] ground truth (normalised to the unit cube or sphere).
      ratio: fraction removed, in [0, 1).
      rng: draws the viewpoint uniformly on the unit sphere when `viewpoint` is None.
      viewpoint: optional [3] fixed viewpoint (PF-Net uses five fixed ones).

    Returns:
      [N - round(ratio * N), 3], the kept points in their original order.
    """
    complete = _as_cloud(complete)
    k = _n_removed(len(complete), ratio)
    centre = random_direction(rng) if viewpoint is None else np.asarray(viewpoint, float)
    if centre.shape != (3,):
        raise ValueError(f"viewpoint must be a [3] vector, got shape {centre.shape}")
    return remove_nearest(complete, centre, k)
