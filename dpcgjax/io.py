"""Point cloud files in and out: `read_points` / `write_points` for every format the field uses.

Point formats: PCD v0.7 (ascii, binary, binary_compressed), point-only PLY, text (.xyz, .txt,
.pts), NumPy (.npy, .npz) and HDF5 (.h5, .hdf5, Completion3D's key ``data``). Mesh files
(.obj, .off, .stl, .glb, .gltf and PLY with faces) are sampled uniformly on their surface.

Every reader returns ``[N, 3] float32`` and refuses anything it would otherwise have to guess
at: a missing file, a truncated or garbled body, a missing x/y/z field, zero points, NaN/inf.
Each error names the file and says what was expected.
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

import numpy as np

from dpcgjax.points import resample

POINT_EXTS = (".pcd", ".ply", ".xyz", ".txt", ".pts", ".npy", ".npz", ".h5", ".hdf5")
MESH_EXTS = (".obj", ".off", ".stl", ".glb", ".gltf", ".ply")
WRITE_EXTS = (".pcd", ".ply", ".npy", ".npz", ".xyz", ".txt", ".pts", ".h5", ".hdf5")
DEFAULT_MESH_POINTS = 16384  # PCN's ground-truth size

_PCD_TYPES = {
    ("F", 4): "<f4",
    ("F", 8): "<f8",
    ("U", 1): "u1",
    ("U", 2): "<u2",
    ("U", 4): "<u4",
    ("U", 8): "<u8",
    ("I", 1): "i1",
    ("I", 2): "<i2",
    ("I", 4): "<i4",
    ("I", 8): "<i8",
}
_PCD_HEADER_MAX = 1 << 16  # a header longer than this is not a PCD header


def read_points(path: str | os.PathLike, n: int | None = None, seed: int = 0) -> np.ndarray:
    """Reads a point cloud, or samples a mesh's surface, as ``[N, 3] float32``.

    Args:
      path: a point file (.pcd .ply .xyz .txt .pts .npy .npz .h5 .hdf5) or a mesh file
        (.obj .off .stl .glb .gltf, or .ply with faces).
      n: meshes: how many surface points to sample (default 16384). Point clouds: if given,
        resample to exactly ``n`` points (PCN's resample_pcd: permute, then duplicate).
      seed: seeds the surface sampling / resampling, so the result is deterministic.

    Returns:
      points: ``[N, 3] float32`` (``N == n`` when ``n`` is given).

    Raises:
      FileNotFoundError: ``path`` does not exist.
      ValueError: unsupported extension, unreadable/truncated body, no x/y/z, zero points,
        NaN/inf values.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no such file" + (" (it is a directory)" if path.is_dir() else "")
        )
    if n is not None and (int(n) != n or n <= 0):
        raise ValueError(f"{path}: n must be a positive integer, got {n!r}")
    ext = path.suffix.lower()
    if is_mesh_file(path):
        return _read_mesh(path, DEFAULT_MESH_POINTS if n is None else int(n), seed)
    readers = {
        ".pcd": _read_pcd,
        ".ply": _read_ply_points,
        ".npy": _read_npy,
        ".npz": _read_npz,
        ".h5": _read_h5,
        ".hdf5": _read_h5,
        ".xyz": _read_text,
        ".txt": _read_text,
        ".pts": _read_text,
    }
    if ext not in readers:
        raise ValueError(
            f"{path}: unsupported extension {ext!r}; expected one of "
            f"{sorted(set(POINT_EXTS + MESH_EXTS))}"
        )
    points = _checked(path, readers[ext](path))
    if n is not None:
        points = resample(points, int(n), np.random.default_rng(seed))
    return points


def is_mesh_file(path: str | os.PathLike) -> bool:
    """True for a mesh file (`read_points` samples its surface), False for a point file.

    Raises:
      ValueError: a .ply file that is not a PLY file.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".ply":
        return path.is_file() and _ply_face_count(path) > 0
    return ext in MESH_EXTS


def write_points(path: str | os.PathLike, points: np.ndarray) -> Path:
    """Writes ``points: [N, 3]`` as float32 to a point file (parent folders are created).

    Formats by extension: .pcd (PCD v0.7 binary, fields x y z float32), .ply (binary
    little-endian, vertices only), .npy, .npz (key ``points``), .xyz/.txt/.pts (9 significant
    digits, so float32 round-trips exactly), .h5/.hdf5 (key ``data``, as Completion3D).

    Returns:
      The path written.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in WRITE_EXTS:
        raise ValueError(
            f"{path}: cannot write extension {ext!r}; expected one of {list(WRITE_EXTS)}"
        )
    pts = _checked(path, np.asarray(points))
    path.parent.mkdir(parents=True, exist_ok=True)
    if ext == ".pcd":
        path.write_bytes(_pcd_header(len(pts)).encode("ascii") + pts.astype("<f4").tobytes())
    elif ext == ".ply":
        header = (
            f"ply\nformat binary_little_endian 1.0\nelement vertex {len(pts)}\n"
            "property float x\nproperty float y\nproperty float z\nend_header\n"
        )
        path.write_bytes(header.encode("ascii") + pts.astype("<f4").tobytes())
    elif ext == ".npy":
        with open(path, "wb") as f:  # a file object keeps np.save from appending ".npy"
            np.save(f, pts)
    elif ext == ".npz":
        with open(path, "wb") as f:
            np.savez(f, points=pts)
    elif ext in (".h5", ".hdf5"):
        import h5py

        with h5py.File(path, "w") as f:
            f.create_dataset("data", data=pts)
    else:
        np.savetxt(path, pts, fmt="%.9g")
    return path


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """Samples ``n`` points uniformly (by area) on a triangle mesh.

    Args:
      vertices: ``[V, 3]``.
      faces: ``[F, 3]`` vertex indices.
      n: number of points.
      seed: the result is a pure function of (mesh, n, seed).

    Returns:
      ``[n, 3] float32`` points on the surface.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    tri = v[f]  # [F, 3, 3]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = area.sum()
    if not np.isfinite(total) or total <= 0:
        raise ValueError(
            f"mesh has zero (or non-finite) surface area ({len(f)} faces); cannot sample it"
        )
    rng = np.random.default_rng(seed)
    face = rng.choice(len(f), size=n, p=area / total)
    # Folding the unit square onto the triangle keeps the density uniform.
    u, w = rng.random((2, n))
    flip = u + w > 1
    u, w = np.where(flip, 1 - u, u), np.where(flip, 1 - w, w)
    a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]
    return (a + u[:, None] * (b - a) + w[:, None] * (c - a)).astype(np.float32)


def read_mesh(path: str | os.PathLike):
    """Loads a mesh file as one ``trimesh.Trimesh`` (scenes are concatenated); no processing."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    # trimesh logs a traceback for every missing texture image; geometry is all we need.
    log = logging.getLogger("trimesh")
    level = log.level
    log.setLevel(logging.CRITICAL)
    try:
        mesh = trimesh.load_mesh(path, process=False)
    except Exception as e:  # trimesh raises many types for a bad file
        raise ValueError(f"{path}: not a readable mesh ({type(e).__name__}: {e})") from e
    finally:
        log.setLevel(level)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path}: holds no triangles; expected a triangle mesh")
    return mesh


# ---------------------------------------------------------------------------------------------
# Shared checks


def _checked(path: Path, points: np.ndarray) -> np.ndarray:
    """Validates ``[N, 3]``, N > 0, all finite; returns a C-contiguous float32 copy."""
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{path}: expected points of shape [N, 3], got {list(points.shape)}")
    if len(points) == 0:
        raise ValueError(f"{path}: has zero points; expected at least one")
    if not np.issubdtype(points.dtype, np.number) or np.issubdtype(
        points.dtype, np.complexfloating
    ):
        raise ValueError(f"{path}: expected real numeric coordinates, got dtype {points.dtype}")
    with np.errstate(over="ignore"):  # values past float32's range become inf, caught below
        out = np.ascontiguousarray(points, dtype=np.float32)
    bad = ~np.isfinite(out).all(axis=1)
    if bad.any():
        rows = np.flatnonzero(bad)
        raise ValueError(
            f"{path}: {len(rows)} of {len(out)} points have NaN/inf coordinates (or "
            f"values beyond float32's range; first rows {rows[:5].tolist()}); "
            "expected finite float32 values"
        )
    return out


def _read_mesh(path: Path, n: int, seed: int) -> np.ndarray:
    mesh = read_mesh(path)
    try:
        pts = sample_surface(mesh.vertices, mesh.faces, n, seed)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    return _checked(path, pts)


# ---------------------------------------------------------------------------------------------
# PCD (https://pointclouds.org/documentation/tutorials/pcd_file_format.html)


def _pcd_header(n: int) -> str:
    return (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\n"
        f"TYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n"
        "DATA binary\n"
    )


def _parse_pcd_header(path: Path, raw: bytes) -> tuple[dict[str, list[str]], int]:
    """Returns the header entries (upper-case key -> values) and the byte offset of the body."""
    header: dict[str, list[str]] = {}
    pos = 0
    while "DATA" not in header:
        end = raw.find(b"\n", pos)
        if end < 0 or end > _PCD_HEADER_MAX:
            raise ValueError(
                f"{path}: not a PCD file (no 'DATA' line in the header); expected a PCD v0.7 header"
            )
        try:
            line = raw[pos:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise ValueError(f"{path}: not a PCD file (binary bytes in the header)") from None
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
    return header, pos


def _pcd_layout(path: Path, header: dict[str, list[str]]) -> tuple[np.dtype, int, str]:
    """The structured dtype of one point, the point count and the DATA encoding."""
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = [t.upper() for t in header["TYPE"]]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        width = int(header["WIDTH"][0]) if "WIDTH" in header else None
        height = int(header.get("HEIGHT", ["1"])[0])
        n = int(header["POINTS"][0]) if "POINTS" in header else width * height
        data = header["DATA"][0].lower()
    except (KeyError, IndexError, ValueError, TypeError) as e:
        raise ValueError(
            f"{path}: malformed PCD header ({type(e).__name__}: {e}); "
            "expected FIELDS, SIZE, TYPE, WIDTH/POINTS and DATA lines"
        ) from None
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise ValueError(
            f"{path}: PCD header FIELDS/SIZE/TYPE/COUNT have different lengths "
            f"({len(fields)}, {len(sizes)}, {len(types)}, {len(counts)})"
        )
    missing = [a for a in "xyz" if a not in fields]
    if missing:
        raise ValueError(
            f"{path}: PCD has no field(s) {missing}; it has fields {fields}, expected x, y and z"
        )
    if n < 0:
        raise ValueError(f"{path}: PCD header declares {n} points")
    names, formats = [], []
    for i, (name, size, typ, count) in enumerate(zip(fields, sizes, types, counts)):
        if (typ, size) not in _PCD_TYPES or count < 1:
            raise ValueError(
                f"{path}: PCD field {name!r} has unsupported TYPE {typ} SIZE {size} COUNT {count}"
            )
        names.append(name if name != "_" else f"_pad{i}")  # '_' marks padding, may repeat
        base = _PCD_TYPES[typ, size]
        formats.append(base if count == 1 else (base, (count,)))
    scalar = [counts[fields.index(a)] == 1 for a in "xyz"]
    if not all(scalar):
        raise ValueError(f"{path}: PCD fields x, y, z must have COUNT 1, got COUNT {counts}")
    return np.dtype({"names": names, "formats": formats}), n, data


def _read_pcd(path: Path) -> np.ndarray:
    raw = path.read_bytes()
    header, offset = _parse_pcd_header(path, raw)
    dtype, n, data = _pcd_layout(path, header)
    body = raw[offset:]
    if data == "ascii":
        # Each count>1 field spreads over `count` columns; x, y, z are count-1 scalars.
        fields = header["FIELDS"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        width = sum(counts)
        starts = np.cumsum([0] + counts[:-1])
        try:
            values = np.array(body.split(), dtype=np.float64)
        except ValueError as e:
            raise ValueError(f"{path}: PCD ascii body has a non-numeric value ({e})") from None
        if values.size != n * width:
            raise ValueError(
                f"{path}: PCD ascii body has {values.size} values; the header "
                f"declares {n} points x {width} values = {n * width} (truncated?)"
            )
        table = values.reshape(n, width)
        cols = [starts[fields.index(a)] for a in "xyz"]
        return table[:, cols]
    if data == "binary":
        need = n * dtype.itemsize
        if len(body) < need:
            raise ValueError(
                f"{path}: PCD binary body has {len(body)} bytes; {n} points of "
                f"{dtype.itemsize} bytes need {need} (truncated file)"
            )
        if body[need:].strip():
            raise ValueError(
                f"{path}: PCD binary body has {len(body) - need} bytes beyond the "
                f"{n} points its header declares"
            )
        rec = np.frombuffer(body, dtype=dtype, count=n)
    elif data == "binary_compressed":
        rec = _pcd_decompress(path, body, dtype, n)
    else:
        raise ValueError(
            f"{path}: unknown PCD DATA {data!r}; expected ascii, binary or binary_compressed"
        )
    return np.stack([rec[a].astype(np.float64) for a in "xyz"], axis=1)


def _pcd_decompress(path: Path, body: bytes, dtype: np.dtype, n: int) -> np.ndarray:
    """binary_compressed: uint32 sizes, then LZF of the fields stored column after column."""
    import lzf  # pypcd4's dependency

    if len(body) < 8:
        raise ValueError(f"{path}: PCD binary_compressed body is {len(body)} bytes (truncated)")
    csize, usize = np.frombuffer(body[:8], "<u4")
    if usize != n * dtype.itemsize or len(body) < 8 + csize:
        raise ValueError(
            f"{path}: PCD binary_compressed sizes do not match the header "
            f"(compressed {csize} of {len(body) - 8} bytes present, uncompressed "
            f"{usize}, expected {n * dtype.itemsize}); truncated or corrupt"
        )
    try:
        buf = lzf.decompress(body[8 : 8 + int(csize)], int(usize)) if n else b""
    except ValueError:  # lzf's own message ("error in compressed data") names no file
        buf = None
    if buf is None or len(buf) != usize:
        raise ValueError(f"{path}: PCD binary_compressed body does not decompress (corrupt)")
    rec = np.empty(n, dtype=dtype)
    offset = 0
    for name in dtype.names:
        size = dtype[name].itemsize * n
        rec[name] = np.frombuffer(
            buf, dtype[name].base, offset=offset, count=size // dtype[name].base.itemsize
        ).reshape(rec[name].shape)
        offset += size
    return rec


# ---------------------------------------------------------------------------------------------
# PLY, text, NumPy, HDF5


def _ply_face_count(path: Path) -> int:
    """The face count a PLY header declares (0 for point-only files)."""
    with open(path, "rb") as f:
        head = f.read(_PCD_HEADER_MAX)
    if not head.startswith(b"ply"):
        raise ValueError(f"{path}: not a PLY file (it does not start with 'ply')")
    end = head.find(b"end_header")
    if end < 0:
        raise ValueError(f"{path}: PLY header has no 'end_header' line (truncated or garbled)")
    found = re.search(rb"element\s+face\s+(\d+)", head[:end])
    return int(found.group(1)) if found else 0


def _read_ply_points(path: Path) -> np.ndarray:
    import trimesh

    declared = re.search(rb"element\s+vertex\s+(\d+)", path.read_bytes()[:_PCD_HEADER_MAX])
    try:
        cloud = trimesh.load(path, file_type="ply", process=False)
        vertices = np.asarray(cloud.vertices)
    except Exception as e:  # trimesh raises many types for a bad file
        raise ValueError(f"{path}: not a readable PLY point cloud ({type(e).__name__}: {e})") from e
    if declared is None or int(declared.group(1)) != len(vertices):
        raise ValueError(
            f"{path}: PLY header declares "
            f"{int(declared.group(1)) if declared else 'no'} vertices, read {len(vertices)}"
        )
    return vertices


def _read_text(path: Path) -> np.ndarray:
    """Whitespace- or comma-separated rows; the first 3 columns are x y z; '#' starts a comment.

    A first line holding one integer (the Leica/.pts point count) is taken as a count and checked.
    """
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text point file (it holds binary bytes)") from None
    rows = [
        (i + 1, line.split("#")[0].replace(",", " ").split())
        for i, line in enumerate(text.splitlines())
    ]
    rows = [(no, cols) for no, cols in rows if cols]
    declared = None
    if rows and len(rows[0][1]) == 1 and rows[0][1][0].isdigit():
        declared = int(rows.pop(0)[1][0])
    if not rows:
        raise ValueError(f"{path}: has zero points; expected rows of 'x y z'")
    width = len(rows[0][1])
    if width < 3:
        raise ValueError(f"{path}: line {rows[0][0]} has {width} columns; expected at least x y z")
    for no, cols in rows:
        if len(cols) != width:
            raise ValueError(
                f"{path}: line {no} has {len(cols)} columns, line {rows[0][0]} has "
                f"{width}; every row must have the same columns"
            )
    try:
        points = np.array([cols[:3] for _, cols in rows], dtype=np.float64)
    except ValueError as e:
        raise ValueError(f"{path}: non-numeric coordinate ({e})") from None
    if declared is not None and declared != len(points):
        raise ValueError(f"{path}: first line declares {declared} points, found {len(points)}")
    return points


def _load_numpy(path: Path):
    try:
        return np.load(path, allow_pickle=False)
    except Exception as e:  # np.load raises ValueError/OSError/EOFError/BadZipFile
        raise ValueError(f"{path}: not a readable NumPy file ({type(e).__name__}: {e})") from e


def _read_npy(path: Path) -> np.ndarray:
    return _load_numpy(path)


def _read_npz(path: Path) -> np.ndarray:
    with _load_numpy(path) as archive:
        keys = list(archive.keys())
        if "points" in keys:
            key = "points"
        elif len(keys) == 1:
            key = keys[0]
        else:
            raise ValueError(f"{path}: npz holds {keys}; expected a key 'points' or a single array")
        try:
            return archive[key]
        except Exception as e:
            raise ValueError(
                f"{path}: npz array {key!r} is unreadable ({type(e).__name__}: {e})"
            ) from e


def _read_h5(path: Path) -> np.ndarray:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            keys = list(f.keys())
            key = next(
                (k for k in ("data", "points") if k in keys), keys[0] if len(keys) == 1 else None
            )
            if key is None or not isinstance(f[key], h5py.Dataset):
                raise ValueError(
                    f"{path}: HDF5 holds {keys}; expected a dataset 'data' "
                    "(Completion3D) or 'points'"
                )
            return f[key][()]
    except OSError as e:
        raise ValueError(f"{path}: not a readable HDF5 file ({e})") from e
