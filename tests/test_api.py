"""The user-facing API and CLI: Completer, normalisation, shipped weights, one-line errors."""

import pathlib
import subprocess
import sys

import numpy as np
import pytest

import dpcgjax
from dpcgjax.api import (
    WEIGHTS_DIR,
    Completer,
    check_cloud,
    denormalize,
    load_weights,
    normalize,
    save_weights,
)

SHIPPED = WEIGHTS_DIR / "cpu.npz"


def test_normalize_round_trip_and_modes():
    rng = np.random.default_rng(0)
    inside = rng.uniform(-0.4, 0.4, (100, 3)).astype(np.float32)
    pts, frame = normalize(inside)
    assert frame.mode == "none" and np.array_equal(pts, inside)
    far = inside * 7 + np.array([100.0, -3.0, 20.0], np.float32)
    pts, frame = normalize(far)
    assert frame.mode == "bbox"
    assert np.allclose((pts.max(0) - pts.min(0)).max(), 0.8, atol=1e-5)
    assert np.allclose(pts.max(0) + pts.min(0), 0, atol=1e-5)
    np.testing.assert_allclose(denormalize(pts, frame), far, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize(
    "cloud, message",
    [
        (np.zeros((10, 3)), "at least 32"),
        (np.zeros((100, 2)), r"\[N, 3\]"),
        (np.full((100, 3), np.nan), "NaN"),
        (np.zeros((100, 3)), "coincide"),
        (np.random.default_rng(0).uniform(0, 1e7, (100, 3)), "plausible"),
    ],
)
def test_bad_clouds_are_named(cloud, message):
    with pytest.raises(ValueError, match=message):
        check_cloud(cloud)


def test_weights_round_trip_and_completer(tmp_path, tiny_weights):
    ed_params, ed_cfg, g_params, gan_cfg = tiny_weights
    path = save_weights(tmp_path / "w.npz", ed_params, ed_cfg, g_params, gan_cfg, dtype=np.float32)
    e2, c2, g2, gc2 = load_weights(path)
    assert c2 == ed_cfg and gc2 == gan_cfg
    completer = Completer.from_checkpoint(path, batch_size=2)
    rng = np.random.default_rng(0)
    clouds = [rng.uniform(-0.3, 0.3, (n, 3)).astype(np.float32) for n in (50, 300, 1000)]
    out = completer.complete(clouds)
    assert [o.shape for o in out] == [(ed_cfg.model.n_dense, 3)] * 3
    one = completer.complete(clouds[1])
    np.testing.assert_allclose(one, out[1], atol=1e-5)
    shifted = completer.complete(
        clouds[1] * 10 + 50
    )  # completed in the normalised frame, mapped back
    assert np.abs(shifted.mean(0) - (clouds[1] * 10 + 50).mean(0)).max() < 5
    with pytest.raises(ValueError, match="generator"):
        Completer(ed_params, ed_cfg, None, None, model="dpcg")


def _cli(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "dpcgjax", *args],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=cwd,
    )


def test_cli_errors_are_one_line(tmp_path):
    out = _cli("complete", str(tmp_path / "missing.pcd"), "-o", str(tmp_path / "x.ply"))
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "missing.pcd" in out.stderr
    bad = tmp_path / "scan.foo"
    bad.write_text("1 2 3\n")
    out = _cli("complete", str(bad), "-o", str(tmp_path / "x.ply"))
    assert out.returncode == 2 and out.stderr.strip().count("\n") == 0
    out = _cli("complete", str(bad), "-o", str(tmp_path / "x.ply"), "--mesh-points", "0")
    last = out.stderr.strip().splitlines()[-1]
    assert out.returncode == 2 and "--mesh-points" in last and "at least 1" in last
    assert "Traceback" not in out.stderr


def test_help_and_import_start_without_jax():
    """`dpcgjax --help` answers at once: neither it nor `import dpcgjax` imports jax, whose
    import takes seconds; the API still loads on first use."""
    code = (
        "import runpy, sys\n"
        "import dpcgjax\n"
        "assert 'jax' not in sys.modules\n"
        "sys.argv = ['dpcgjax', 'complete', '--help']\n"
        "try:\n"
        "    runpy.run_module('dpcgjax', run_name='__main__')\n"
        "except SystemExit as e:\n"
        "    assert e.code == 0, e.code\n"
        "assert 'jax' not in sys.modules, 'jax imported'\n"
        "assert dpcgjax.load.__module__ == 'dpcgjax.api' and 'jax' in sys.modules\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "--fit-scan" in out.stdout


def test_shipped_weights_complete_a_real_scan(tmp_path, example_scans):
    """The README's `python -m dpcgjax complete examples/scans/car.pcd -o car_completed.ply`,
    run from the repository root as written (the output path aside)."""
    assert SHIPPED.exists(), "shipped weights dpcgjax/weights/cpu.npz are missing"
    assert SHIPPED.stat().st_size < 25 * 2**20
    dst = tmp_path / "car_completed.ply"
    out = _cli(
        "complete",
        "examples/scans/car.pcd",
        "-o",
        str(dst),
        "--render",
        str(tmp_path / "car.png"),
        cwd=example_scans.parents[1],
    )
    assert out.returncode == 0, out.stderr[-2000:]
    from dpcgjax.io import read_points

    dense = read_points(dst)
    scan = read_points(example_scans / "car.pcd")
    assert f"({len(scan)} points)" in out.stdout  # the scan's own count, not the resampled 16384
    assert dense.shape == (16384, 3) and np.isfinite(dense).all()
    # The completion overlays the scan: the scan's points lie near the completed surface.
    from scipy.spatial import cKDTree

    d, _ = cKDTree(dense).query(scan)
    assert np.median(d) < 0.1
    assert (tmp_path / "car.png").exists()


def test_weights_back_to_runs(tmp_path, tiny_weights):
    """A weights file written back as runs restores the same parameters and completes alike."""
    import jax

    from dpcgjax.runs import load_ed, load_gan, weights_to_runs

    ed_params, ed_cfg, g_params, gan_cfg = tiny_weights
    path = save_weights(tmp_path / "w.npz", ed_params, ed_cfg, g_params, gan_cfg, dtype=np.float32)
    weights_to_runs(path, tmp_path / "ed", tmp_path / "gan")
    e2, c2 = load_ed(tmp_path / "ed")
    g2, gc2 = load_gan(tmp_path / "gan", ed_cfg.model.gfv_dim)
    assert c2 == ed_cfg and gc2 == gan_cfg
    for a, b in ((ed_params, e2), (g_params, g2)):
        assert jax.tree.all(
            jax.tree.map(lambda u, v: bool(np.array_equal(np.asarray(u), np.asarray(v))), a, b)
        )
    cloud = np.random.default_rng(1).uniform(-0.3, 0.3, (400, 3)).astype(np.float32)
    from_file = Completer.from_checkpoint(path, batch_size=1).complete(cloud)
    from_runs = Completer.from_checkpoint(tmp_path / "gan", batch_size=1).complete(cloud)
    np.testing.assert_array_equal(from_file, from_runs)
    with pytest.raises(FileExistsError, match="already holds a run"):
        weights_to_runs(path, tmp_path / "ed")


def test_weights_back_to_runs_record_what_a_gan_trained_there_records(tmp_path, tiny_weights):
    """The imported GAN's ed.json is the one `train.gan` writes for that folder, so that training
    on in it is not refused as a run of other settings."""
    import dataclasses
    import json

    from dpcgjax.runs import data_root, weights_to_runs
    from dpcgjax.train.gan import GANTask

    ed_params, ed_cfg, g_params, gan_cfg = tiny_weights
    (tmp_path / "data").mkdir()
    cfg = dataclasses.replace(ed_cfg, data=dataclasses.replace(ed_cfg.data, root="data"))
    path = save_weights(tmp_path / "w.npz", ed_params, cfg, g_params, gan_cfg, dtype=np.float32)
    with pytest.MonkeyPatch.context() as m:
        m.chdir(tmp_path)  # the config's relative root is read from here
        weights_to_runs(path, "ed", "gan")
        written = json.loads(pathlib.Path("gan/ed.json").read_text())
        assert written["data_root"] == str(tmp_path / "data") == data_root(cfg)
        want = GANTask(tmp_path / "ed").sidecars(gan_cfg, tmp_path / "gan")["ed.json"]
    assert written == want


def test_weights_back_to_runs_replace_planted_links_instead_of_writing_through(
    tmp_path, tiny_weights
):
    from dpcgjax.runs import load_gan, weights_to_runs

    ed_params, ed_cfg, g_params, gan_cfg = tiny_weights
    path = save_weights(tmp_path / "w.npz", ed_params, ed_cfg, g_params, gan_cfg)
    victim = tmp_path / "victim.json"
    victim.write_text("precious")
    planted = [tmp_path / "ed" / "config.json", tmp_path / "ed" / "summary.json"]
    planted += [tmp_path / "gan" / n for n in ("config.json", "summary.json", "ed.json")]
    for link in planted:
        link.parent.mkdir(exist_ok=True)
        link.symlink_to(victim)
    weights_to_runs(path, tmp_path / "ed", tmp_path / "gan")
    assert victim.read_text() == "precious"
    assert not any(p.is_symlink() for p in planted)
    load_gan(tmp_path / "gan", ed_cfg.model.gfv_dim)


def test_experiments_use_the_shipped_weights(tmp_path):
    """With no runs, the experiments' N-DPC and DPCG-Net are the shipped weights, not a 45-min
    training."""
    import json

    from experiments import registry

    runs = registry.Runs(preset="cpu", root=tmp_path)
    assert registry.ensure_gan(runs, train_missing=False) == runs.gan_dir()
    assert registry.ensure_ed(runs, train_missing=False) == runs.ed_dir()
    assert "imported_from" in json.loads((runs.ed_dir() / "summary.json").read_text())
    # another dataset, or a variant, is never served by the shipped weights
    with pytest.raises(FileNotFoundError):
        registry.ensure_gan(runs, feature_loss="l2", train_missing=False)
    other = registry.Runs(preset="cpu", root=tmp_path / "other", data=str(tmp_path))
    assert not registry.import_shipped(other)


# ---------------------------------------------------------------------------------------------
# Reliability: what a careless call must not do silently (docs/reliability.md).


def test_completer_accepts_jax_arrays(tiny_weights):
    import jax.numpy as jnp

    ed_params, ed_cfg, g_params, gan_cfg = tiny_weights
    completer = Completer(ed_params, ed_cfg, g_params, gan_cfg, batch_size=2)
    cloud = np.random.default_rng(0).uniform(-0.3, 0.3, (200, 3)).astype(np.float32)
    np.testing.assert_array_equal(completer.complete(jnp.asarray(cloud)), completer.complete(cloud))
    both = completer.complete(jnp.stack([jnp.asarray(cloud)] * 2))
    assert len(both) == 2 and both[0].shape == (ed_cfg.model.n_dense, 3)


def test_keep_input_puts_the_scan_into_the_completion_in_its_own_frame(tiny_weights):
    ed_params, ed_cfg, g_params, gan_cfg = tiny_weights
    completer = Completer(ed_params, ed_cfg, g_params, gan_cfg, batch_size=2)
    cloud = np.random.default_rng(0).uniform(2.0, 3.0, (40, 3)).astype(np.float32)
    assert 2 * len(cloud) <= ed_cfg.model.n_dense  # under keep_observed's share: all kept
    plain = completer.complete(cloud)
    kept = completer.complete(cloud, keep_input=True)
    assert kept.shape == plain.shape and kept.dtype == np.float32
    assert {tuple(r) for r in kept[:40].tolist()} == {tuple(r) for r in cloud.tolist()}
    assert {tuple(r) for r in kept[40:].tolist()} <= {tuple(r) for r in plain.tolist()}


def test_tiny_scale_clouds_complete_in_their_own_frame(tiny_weights):
    """A cloud at a 1e-5 scale lies inside the training box, but is not a unit-sized object:
    it is rescaled, and the completion comes back at the cloud's own scale and place."""
    ed_params, ed_cfg, g_params, gan_cfg = tiny_weights
    completer = Completer(ed_params, ed_cfg, g_params, gan_cfg, batch_size=1)
    cloud = np.random.default_rng(0).uniform(-0.3, 0.3, (300, 3)).astype(np.float32)
    small = cloud * 1e-5 + np.float32(1e-4)
    (out,), (frame,) = completer.complete_with_frames([small])
    assert frame.mode == "bbox"
    extent = (small.max(0) - small.min(0)).max()
    assert (out.max(0) - out.min(0)).max() < 10 * extent
    assert np.abs(out.mean(0) - small.mean(0)).max() < 5 * extent


def test_bad_weights_files_give_one_line_errors(tmp_path, tiny_weights):
    points = tmp_path / "points.npz"
    np.savez(points, points=np.zeros((10, 3), np.float32))
    good = save_weights(tmp_path / "w.npz", *tiny_weights, dtype=np.float32)
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    for path in (points, truncated):
        with pytest.raises(ValueError, match="not a readable weights file") as e:
            load_weights(path)
        assert "\n" not in str(e.value)
    scan = _write_cloud(tmp_path / "x.xyz", 100)
    out = _cli("complete", str(scan), "-o", str(tmp_path / "o.ply"), "--weights", str(truncated))
    assert out.returncode == 2 and out.stderr.strip().count("\n") == 0
    assert "not a readable weights file" in out.stderr


def _write_cloud(path, n, seed=0):
    from dpcgjax.io import write_points

    return write_points(
        path, np.random.default_rng(seed).uniform(-0.3, 0.3, (n, 3)).astype(np.float32)
    )


def test_complete_refuses_to_overwrite_its_input(tmp_path, capsys):
    from dpcgjax.__main__ import main

    scan = _write_cloud(tmp_path / "scan.ply", 100)
    before = scan.read_bytes()
    with pytest.raises(SystemExit) as e:
        main(["complete", str(scan), "-o", str(scan)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.startswith("dpcgjax: error: ") and "one of the inputs" in err
    assert scan.read_bytes() == before


def test_fit_scan_without_g_is_refused_before_anything_is_read(tmp_path, capsys):
    from dpcgjax.__main__ import main

    out = tmp_path / "out.ply"
    with pytest.raises(SystemExit) as e:
        main(
            [
                "complete",
                str(tmp_path / "absent.ply"),
                "-o",
                str(out),
                "--fit-scan",
                "--model",
                "ned",
            ]
        )
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and err.startswith("dpcgjax: error: ") and "no G" in err
    assert len(err.splitlines()) == 1 and not out.exists()


def test_inputs_of_one_stem_get_distinct_outputs(tmp_path):
    from dpcgjax.__main__ import _outputs

    a, b = tmp_path / "a" / "scan.pcd", tmp_path / "b" / "scan.pcd"
    outs = _outputs([a, b, tmp_path / "other.pcd"], tmp_path / "out")
    assert len(set(outs)) == 3
    assert [o.name for o in outs] == [
        "scan_completed.ply",
        "scan-2_completed.ply",
        "other_completed.ply",
    ]
    with pytest.raises(ValueError, match="one of the inputs"):
        _outputs([a, b, tmp_path / "out" / "scan-2_completed.ply"], tmp_path / "out")


def test_cli_checks_the_point_minimum_on_the_files_own_points(tmp_path):
    scan = _write_cloud(tmp_path / "few.xyz", 31)
    out = _cli("complete", str(scan), "-o", str(tmp_path / "few_completed.ply"))
    assert out.returncode == 2 and "31 points" in out.stderr, out.stderr[-500:]
    assert not (tmp_path / "few_completed.ply").exists()


def test_demo_writes_outside_the_tracked_results():
    from dpcgjax.__main__ import build_parser

    out = build_parser().parse_args(["demo"]).out
    assert not out.startswith("results")


def test_an_unknown_experiment_model_is_named_as_a_model(tmp_path, capsys):
    from experiments import masking_sweep

    argv = [
        "--config",
        "tiny",
        "--models",
        "foo",
        "--runs",
        str(tmp_path),
        "--out",
        str(tmp_path),
        "--data",
        str(tmp_path / "nowhere"),
    ]
    with pytest.raises(SystemExit) as e:
        masking_sweep.main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.startswith("error: ")
    assert "--models" in err and "foo" in err and "--decoder" not in err


def test_the_default_weights_are_shipped_and_used_by_load_and_the_cli():
    from dpcgjax import __main__ as cli
    from dpcgjax.api import DEFAULT_WEIGHTS, resolve_checkpoint

    assert resolve_checkpoint(DEFAULT_WEIGHTS) == WEIGHTS_DIR / f"{DEFAULT_WEIGHTS}.npz"
    args = cli.build_parser().parse_args(["complete", "scan.pcd", "-o", "out.ply"])
    assert args.weights == DEFAULT_WEIGHTS
    assert dpcgjax.load.__defaults__[0] == DEFAULT_WEIGHTS
