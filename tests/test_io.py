"""read_points / write_points against real files and independent parsers (pypcd4, trimesh)."""

import re

import h5py
import numpy as np
import pytest
import trimesh
from pypcd4 import Encoding, PointCloud

from dpcgjax.io import read_points, sample_surface, write_points

PCN_DEMO_COUNTS = {"airplane": 753, "car": 1511, "chair": 1193, "lamp": 1715}


def _header_and_numpy(path):
    """An independent ascii-PCD parse: the header's POINTS line, then numpy on the body."""
    lines = path.read_text().splitlines()
    header = {ln.split()[0]: ln.split()[1:] for ln in lines[:11] if ln and not ln.startswith("#")}
    start = next(i for i, ln in enumerate(lines) if ln.startswith("DATA")) + 1
    return int(header["POINTS"][0]), np.loadtxt(lines[start:], dtype=np.float32)


@pytest.mark.parametrize("name", sorted(PCN_DEMO_COUNTS))
def test_real_pcn_scans(example_scans, name):
    path = example_scans / f"{name}.pcd"
    pts = read_points(path)
    assert pts.shape == (PCN_DEMO_COUNTS[name], 3) and pts.dtype == np.float32
    declared, ref = _header_and_numpy(path)
    assert declared == PCN_DEMO_COUNTS[name]
    np.testing.assert_array_equal(pts, ref)
    np.testing.assert_array_equal(pts, PointCloud.from_path(path).numpy(("x", "y", "z")))


@pytest.mark.parametrize("name", ["featuretype", "fuze", "reference", "suzanne"])
def test_real_meshes_sample_on_surface(data_files, name):
    path = data_files / "meshes" / f"{name}.ply"
    pts = read_points(path, n=400, seed=3)
    assert pts.shape == (400, 3) and pts.dtype == np.float32
    mesh = trimesh.load_mesh(path, process=False)
    _, dist, _ = trimesh.proximity.closest_point(mesh, pts)
    assert dist.max() < 1e-5 * mesh.scale
    np.testing.assert_array_equal(pts, read_points(path, n=400, seed=3))  # deterministic
    assert not np.array_equal(pts, read_points(path, n=400, seed=4))
    assert read_points(path).shape == (16384, 3)  # default size: PCN's ground truth


def test_surface_sampling_is_area_uniform():
    box = trimesh.creation.box(extents=(1.0, 2.0, 4.0))
    pts = sample_surface(box.vertices, box.faces, 40_000, seed=0)
    # Points on the +-z faces (area 2 each of total 28) vs the +-x faces (area 8 each).
    on_z = np.isclose(np.abs(pts[:, 2]), 2.0, atol=1e-6).mean()
    on_x = np.isclose(np.abs(pts[:, 0]), 0.5, atol=1e-6).mean()
    assert abs(on_z - 4 / 28) < 0.01 and abs(on_x - 16 / 28) < 0.01
    # Within one face, uniform: the mean of a face's points is its centre.
    top = pts[np.isclose(pts[:, 2], 2.0, atol=1e-6)]
    np.testing.assert_allclose(top[:, :2].mean(0), [0, 0], atol=0.02)


@pytest.mark.parametrize("ext", [".pcd", ".ply", ".npy", ".npz", ".xyz", ".txt", ".pts", ".h5"])
def test_write_read_round_trip(tmp_path, ext):
    pts = np.random.default_rng(0).normal(size=(257, 3)).astype(np.float32) * 10
    path = write_points(tmp_path / "sub" / f"cloud{ext}", pts)
    assert path.exists()
    np.testing.assert_array_equal(read_points(path), pts)


def test_pcd_writer_is_pcd_v07_binary_that_pypcd4_reads(tmp_path):
    pts = np.random.default_rng(1).random((100, 3)).astype(np.float32)
    path = write_points(tmp_path / "a.pcd", pts)
    head = path.read_bytes()[:400].decode("ascii", "replace")
    assert "VERSION 0.7" in head and "FIELDS x y z" in head and "DATA binary\n" in head
    np.testing.assert_array_equal(PointCloud.from_path(path).numpy(("x", "y", "z")), pts)


def test_pcd_binary_compressed_and_extra_fields(tmp_path):
    rng = np.random.default_rng(2)
    xyzi = rng.random((300, 4)).astype(np.float32)
    for enc in (Encoding.BINARY_COMPRESSED, Encoding.BINARY, Encoding.ASCII):
        path = tmp_path / f"i_{enc.value}.pcd"
        PointCloud.from_xyzi_points(xyzi).save(path, encoding=enc)
        np.testing.assert_allclose(read_points(path), xyzi[:, :3], rtol=1e-6)


def test_read_points_resamples_clouds_when_n_given(tmp_path):
    pts = np.random.default_rng(3).random((50, 3)).astype(np.float32)
    path = write_points(tmp_path / "a.npy", pts)
    more, fewer = read_points(path, n=80, seed=1), read_points(path, n=20, seed=1)
    assert more.shape == (80, 3) and fewer.shape == (20, 3)
    assert len(np.unique(more, axis=0)) == 50  # every point kept, then duplicates
    assert len(np.unique(fewer, axis=0)) == 20


def _pcd(header_fields="x y z", n=2, data="ascii", body="1 2 3\n4 5 6\n"):
    k = len(header_fields.split())
    return (
        f"VERSION 0.7\nFIELDS {header_fields}\nSIZE {' '.join(['4'] * k)}\nTYPE "
        f"{' '.join(['F'] * k)}\n"
        f"COUNT {' '.join(['1'] * k)}\nWIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA {data}\n{body}"
    ).encode()


BAD_FILES = {
    "truncated.pcd": (
        lambda: _pcd(n=3, data="binary", body="") + np.zeros(20, "u1").tobytes(),
        "truncated",
    ),
    "short_ascii.pcd": (lambda: _pcd(n=3), "truncated"),
    "garbage.pcd": (lambda: bytes(range(256)) * 8, "not a PCD file"),
    "noz.pcd": (lambda: _pcd("x y intensity", body="1 2 3\n4 5 6\n"), "no field(s) ['z']"),
    "zero.pcd": (lambda: _pcd(n=0, body=""), "zero points"),
    "nan.pcd": (lambda: _pcd(body="1 nan 3\n4 5 6\n"), "NaN/inf"),
    "word.pcd": (lambda: _pcd(body="1 2 3\n4 five 6\n"), "non-numeric"),
    "garbage.ply": (lambda: b"ply\nthis is not a header\n" + bytes(200), "end_header"),
    "truncated.ply": (
        lambda: (
            b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\n"
            b"property float y\nproperty float z\nend_header\n" + bytes(50)
        ),
        "PLY",
    ),
    "notply.ply": (lambda: b"solid nothing\n", "not a PLY file"),
    "ragged.xyz": (lambda: b"1 2 3\n4 5 6 7\n", "line 2 has 4 columns"),
    "two.xyz": (lambda: b"1 2\n3 4\n", "expected at least x y z"),
    "empty.xyz": (lambda: b"# only a comment\n", "zero points"),
    "inf.txt": (lambda: b"1,2,3\n4,inf,6\n", "NaN/inf"),
    "count.pts": (lambda: b"3\n1 2 3\n4 5 6\n", "declares 3 points, found 2"),
    "garbage.npy": (lambda: b"\x93NUMPY garbage" + bytes(30), "not a readable NumPy file"),
    "garbage.h5": (lambda: b"not hdf5 at all" * 10, "not a readable HDF5 file"),
    "garbage.obj": (lambda: b"this is not an obj file\n", "no triangles"),
    "cloud.foo": (lambda: b"1 2 3\n", "unsupported extension '.foo'"),
}


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_bad_files_raise_naming_the_file(tmp_path, name):
    make, message = BAD_FILES[name]
    path = tmp_path / name
    path.write_bytes(make())
    with pytest.raises(ValueError, match=re.escape(message)) as err:
        read_points(path)
    assert str(path) in str(err.value)


def test_bad_arrays_raise_naming_the_file(tmp_path):
    cases = {
        "inf.npy": np.array([[0, 0, np.inf]], np.float32),
        "empty.npy": np.zeros((0, 3)),
        "shape.npy": np.zeros((4, 2)),
        "big.npy": np.array([[1e300, 0, 0]]),
    }
    for name, arr in cases.items():
        np.save(tmp_path / name, arr)
        with pytest.raises(ValueError, match=re.escape(str(tmp_path / name))):
            read_points(tmp_path / name)
    np.savez(tmp_path / "two.npz", a=np.zeros((2, 3)), b=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="expected a key 'points'"):
        read_points(tmp_path / "two.npz")
    with h5py.File(tmp_path / "keys.h5", "w") as f:
        f["a"], f["b"] = np.zeros((2, 3)), np.zeros((2, 3))
    with pytest.raises(ValueError, match="expected a dataset 'data'"):
        read_points(tmp_path / "keys.h5")


def test_missing_file_and_bad_writes(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pcd"):
        read_points(tmp_path / "nope.pcd")
    with pytest.raises(ValueError, match="NaN/inf"):
        write_points(tmp_path / "a.pcd", np.array([[0, np.nan, 0]]))
    with pytest.raises(ValueError, match=r"shape \[N, 3\]"):
        write_points(tmp_path / "a.pcd", np.zeros((5, 4)))
    with pytest.raises(ValueError, match="cannot write extension '.obj'"):
        write_points(tmp_path / "a.obj", np.zeros((5, 3)))
    with pytest.raises(ValueError, match="zero points"):
        write_points(tmp_path / "a.ply", np.zeros((0, 3)))


@pytest.mark.parametrize("ext", [".obj", ".off", ".stl", ".glb", ".ply"])
def test_mesh_formats_sample_on_the_surface(tmp_path, ext):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=2.0)
    path = tmp_path / f"sphere{ext}"
    mesh.export(path)
    pts = read_points(path, n=300, seed=0)
    assert pts.shape == (300, 3)
    _, dist, _ = trimesh.proximity.closest_point(mesh, pts)
    assert dist.max() < 1e-5
