"""docs/usage.md's figure command (examples/usage_figures.py) on a small case, checked against
the normalisation rules it illustrates, computed here independently."""

import importlib.util

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dpcgjax.api import normalize
from dpcgjax.io import read_points
from tests.conftest import EXAMPLE_SCANS, REPO


@pytest.fixture(scope="module")
def usage_figures():
    spec = importlib.util.spec_from_file_location(
        "usage_figures", REPO / "examples" / "usage_figures.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_figure_command_draws_its_cases(usage_figures, tmp_path, monkeypatch):
    monkeypatch.chdir(REPO)  # the docs run it from the repository root, with relative paths
    argv = ["--scan", "examples/scans/airplane.pcd", "--weights", "cpu", "--model", "ned"]
    report = usage_figures.main(argv + ["--cases", "bbox,keep-input", "--out", str(tmp_path)])
    assert list(report) == ["bbox", "keep-input"]
    for name, row in report.items():
        assert row["figure"] == str(tmp_path / f"usage-{name}.png")
        assert (tmp_path / f"usage-{name}.png").stat().st_size > 5_000, name
    # A scan in metres goes through its bounding box; a PCN-normalised one is kept as it is.
    assert report["bbox"]["mode"] == "bbox" and report["keep-input"]["mode"] == "none"
    # The completion overlays the scan in the frame the model saw; kept points are exact.
    assert 1e-6 < report["bbox"]["median"] < 0.05
    assert report["keep-input"]["p95"] < 1e-6


def test_unknown_case_is_one_line_error(usage_figures, capsys):
    with pytest.raises(SystemExit) as exit_:
        usage_figures.main(["--cases", "bbox,upside-down"])
    assert exit_.value.code == 2
    assert "unknown case(s) upside-down" in capsys.readouterr().err


def test_each_case_gets_the_normalisation_it_illustrates(usage_figures):
    scan = read_points(EXAMPLE_SCANS / "car.pcd")
    modes = {n: normalize(c)[1].mode for n, (c, _) in usage_figures.cases(scan).items()}
    # a turned scan still fits the box, so nothing warns that it is on its side
    assert modes == {
        "normalised": "none",
        "bbox": "bbox",
        "wrong-orientation": "none",
        "keep-input": "none",
    }


def test_bbox_case_is_the_scan_moved_into_a_sensor_frame(usage_figures):
    scan = read_points(EXAMPLE_SCANS / "car.pcd")
    cloud, keep = usage_figures.cases(scan)["bbox"]
    assert not keep
    lo, hi = cloud.min(0), cloud.max(0)
    # The rule the completer applies (centre of the bounding box, longest side 0.8) maps it
    # onto the scan scaled by 0.8 / its own longest side, up to a shift.
    model_frame = (cloud - (lo + hi) / 2) / ((hi - lo).max() / 0.8)
    s_lo, s_hi = scan.min(0), scan.max(0)
    expected = (scan - (s_lo + s_hi) / 2) * (0.8 / (s_hi - s_lo).max())
    np.testing.assert_allclose(model_frame, expected, atol=1e-5)
    assert np.abs(cloud).max() > 10  # far outside the training box: bbox mode applies


def test_turned_case_is_z_up(usage_figures):
    scan = read_points(EXAMPLE_SCANS / "lamp.pcd")  # tall along +y
    cloud, _ = usage_figures.cases(scan)["wrong-orientation"]
    extent = cloud.max(0) - cloud.min(0)
    assert np.argmax(extent) == 2  # the lamp's height is now along z
    # a rotation: distances between points are unchanged
    i = np.arange(0, len(scan), 37)
    np.testing.assert_allclose(
        cKDTree(cloud[i]).sparse_distance_matrix(cKDTree(cloud[i]), 0.3).toarray(),
        cKDTree(scan[i]).sparse_distance_matrix(cKDTree(scan[i]), 0.3).toarray(),
        atol=1e-5,
    )
