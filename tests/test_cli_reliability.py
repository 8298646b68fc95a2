"""`dpcgjax complete` and `export-weights`: every output kept, bad flags refused before the work,
and every error a user can cause is one line naming the file."""

import pathlib
import shutil

import numpy as np
import pytest

from dpcgjax import __main__ as cli
from dpcgjax.io import read_points, write_points

SCANS = pathlib.Path(__file__).resolve().parents[1] / "examples" / "scans"


def _fails(argv, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1, err
    return err


def test_outputs_of_colliding_stems_are_all_distinct(tmp_path):
    inputs = [pathlib.Path(p) for p in ("a/scan.pcd", "b/scan.pcd", "scan-2.pcd", "c/scan.pcd")]
    outputs = cli._outputs(inputs, tmp_path / "out")
    names = [p.name for p in outputs]
    assert len(set(names)) == 4
    assert names[:2] == ["scan_completed.ply", "scan-2_completed.ply"]


def test_a_short_file_among_several_is_named(tmp_path, capsys):
    short = write_points(tmp_path / "short.npy", np.random.default_rng(0).random((31, 3)))
    err = _fails(
        ["complete", str(SCANS / "car.pcd"), str(short), "-o", str(tmp_path / "o")], capsys
    )
    assert f"{short}: 31 points" in err and not (tmp_path / "o").exists()


def test_a_corrupt_compressed_pcd_is_named(tmp_path, capsys):
    n = 300
    body = np.repeat(np.arange(n * 3 // 9, dtype="<f4"), 9).tobytes()
    packed = b"\xff" * 200  # LZF that does not decompress
    header = (
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary_compressed\n"
    ).encode()
    path = tmp_path / "bad.pcd"
    sizes = np.array([len(packed), len(body)], "<u4").tobytes()
    path.write_bytes(header + sizes + packed)
    with pytest.raises(ValueError, match=r"bad.pcd: PCD binary_compressed body does not"):
        read_points(path)
    err = _fails(["complete", str(path), "-o", str(tmp_path / "o.ply")], capsys)
    assert str(path) in err


@pytest.mark.parametrize("render", ["fig.xyz", "/proc/dpcgjax-test/x.png"])
def test_a_bad_render_path_is_refused_before_any_completion(tmp_path, render, capsys):
    out = tmp_path / "out"
    render = render if render.startswith("/") else str(tmp_path / render)
    err = _fails(["complete", str(SCANS / "car.pcd"), "-o", str(out), "--render", render], capsys)
    assert "--render" in err and not out.exists()  # not even an empty folder


def test_an_unwritable_output_is_refused_before_any_completion(tmp_path, capsys):
    err = _fails(["complete", str(SCANS / "car.pcd"), "-o", "/proc/dpcgjax-test/o.ply"], capsys)
    assert "cannot write there" in err
    (tmp_path / "f").write_text("x")
    err = _fails(["complete", str(SCANS / "car.pcd"), "-o", str(tmp_path / "f" / "o.ply")], capsys)
    assert "cannot write there" in err and (tmp_path / "f").read_text() == "x"


def test_render_without_a_suffix_prints_the_file_it_wrote(tmp_path, capsys):
    scan = shutil.copy(SCANS / "car.pcd", tmp_path / "car.pcd")
    cli.main(
        ["complete", str(scan), "-o", str(tmp_path / "c.ply"), "--render", str(tmp_path / "fig")]
    )
    out = capsys.readouterr().out
    assert f"figure: {tmp_path / 'fig.png'}\n" in out and (tmp_path / "fig.png").exists()
