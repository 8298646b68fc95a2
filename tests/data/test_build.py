"""The synthetic build: PCN layout, split file, caches, determinism across workers, resuming."""

import json
import pathlib

import numpy as np
import pytest

from dpcgjax.data import build as B
from dpcgjax.data.__main__ import main as data_main
from dpcgjax.data.pcn import cache_path, read_packed
from dpcgjax.data.synthetic import SYNSETS
from dpcgjax.io import read_points

CATS = ("car", "chair")


def _expected_files(per_category, categories):
    files = {"PCN.json", B.MANIFEST} | {f"cache/{s}.npz" for s in B.SPLITS}
    sizes = B.split_sizes(per_category)
    for c in categories:
        index = 0
        for split in B.SPLITS:
            for _ in range(sizes[split]):
                mid = f"syn_{c}_{index:05d}"
                files.add(f"{split}/complete/{SYNSETS[c]}/{mid}.pcd")
                files |= {
                    f"{split}/partial/{SYNSETS[c]}/{mid}/{v:02d}.pcd"
                    for v in range(8 if split == "train" else 1)
                }
                index += 1
    return files


def _tree(root: pathlib.Path):
    return {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("syn") / "data"
    return B.build(root, per_category=3, seed=0, workers=1, categories=CATS, progress=False)


def test_split_sizes():
    assert B.split_sizes(80) == {"train": 64, "val": 8, "test": 8}
    assert B.split_sizes(3) == {"train": 1, "val": 1, "test": 1}
    assert B.split_sizes(14) == {"train": 12, "val": 1, "test": 1}
    with pytest.raises(ValueError, match="at least 3"):
        B.split_sizes(2)


def test_layout_is_exactly_pcn(built):
    assert _tree(built) == _expected_files(3, CATS)


def test_split_file_schema(built, data_files):
    ours = json.loads((built / "PCN.json").read_text())
    theirs = json.loads((data_files / "pcn_meta" / "PCN.json").read_text())
    assert [set(e) for e in ours] == [set(theirs[0])] * len(CATS)
    assert [e["taxonomy_name"] for e in ours] == list(CATS)
    assert ours[1] == {
        "taxonomy_id": "03001627",
        "taxonomy_name": "chair",
        "train": ["syn_chair_00000"],
        "val": ["syn_chair_00001"],
        "test": ["syn_chair_00002"],
    }


def test_caches_hold_every_view(built):
    for split in B.SPLITS:
        packed = read_packed(cache_path(built, split))
        assert packed.complete.shape == (len(CATS), 16384, 3)
        assert len(packed) == len(CATS) * (8 if split == "train" else 1)
    train = read_packed(cache_path(built, "train"))
    model = B.ModelTask("chair", 0, "train", 0)
    complete, views = B.model_data(model)
    m = list(train.model_ids).index(model.model_id)
    np.testing.assert_array_equal(train.complete[m], complete)
    first = int(np.flatnonzero(train.partial_model == m)[0])
    np.testing.assert_array_equal(train.partial(first), views[0])


def test_files_are_the_seeded_models(built):
    task = B.ModelTask("car", 1, "val", 0)
    complete, views = B.model_data(task)
    cpath, vpaths = B.model_paths(built, task)
    np.testing.assert_array_equal(read_points(cpath), complete)
    np.testing.assert_array_equal(read_points(vpaths[0]), views[0])
    assert complete.shape == (16384, 3) and np.all(np.abs(complete) <= 0.5 + 1e-6)


def test_resume_redoes_only_the_missing_model(built, tmp_path):
    before = {f: (built / f).stat().st_mtime_ns for f in _tree(built) if f.endswith(".pcd")}
    victim = B.ModelTask("chair", 0, "train", 0)
    cpath, vpaths = B.model_paths(built, victim)
    old = cpath.read_bytes()
    cpath.unlink()  # as if the build died after the views landed and before the ground truth
    (vpaths[3]).unlink()
    B.build(built, per_category=3, seed=0, workers=1, categories=CATS, progress=False)
    after = {f: (built / f).stat().st_mtime_ns for f in _tree(built) if f.endswith(".pcd")}
    assert set(after) == set(before)
    changed = {f for f in before if after[f] != before[f]}
    assert changed == {str(p.relative_to(built)) for p in (cpath, *vpaths)}
    assert cpath.read_bytes() == old
    assert not (built / ".tmp").exists()


def test_two_workers_write_the_same_bytes(built, tmp_path):
    other = B.build(
        tmp_path / "w2", per_category=3, seed=0, workers=2, categories=("car",), progress=False
    )
    for task in B.plan(3, 0, ("car",)):
        for a, b in zip(B.model_paths(built, task)[1], B.model_paths(other, task)[1]):
            assert a.read_bytes() == b.read_bytes()


def test_refuses_to_mix_builds(built, tmp_path):
    with pytest.raises(ValueError, match="per_category=3"):
        B.build(built, per_category=4, seed=0, categories=CATS, progress=False)
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not a synthetic build"):
        B.build(tmp_path / "foreign", per_category=3, progress=False)
    with pytest.raises(ValueError, match="unknown or no categories"):
        B.plan(3, 0, ("bicycle",))


def test_ensure_dataset_builds_once(tmp_path, monkeypatch):
    monkeypatch.setenv(B.ENV_ROOT, str(tmp_path / "synthetic"))
    assert B.default_root() == tmp_path / "synthetic"
    root = B.ensure_dataset(per_category=3, seed=1, workers=1, progress=False)
    assert root == tmp_path / "synthetic-n3-s1"  # non-default sizes never collide with the default
    assert B.is_built(root, 3, 1) and not B.is_built(root, 4, 1) and not B.is_built(root, 3, 0)
    assert not B.is_built(root, 3, 1, categories=("car",))
    stamp = (root / "PCN.json").stat().st_mtime_ns
    assert B.ensure_dataset(per_category=3, seed=1, progress=False) == root
    assert B.ensure_dataset(root, progress=False) == root  # any size it holds
    assert (root / "PCN.json").stat().st_mtime_ns == stamp


def test_cli(tmp_path, capsys):
    data_main(
        [
            "build",
            "--out",
            str(tmp_path / "cli"),
            "--per-category",
            "3",
            "--categories",
            "lamp",
            "--workers",
            "1",
            "--quiet",
        ]
    )
    assert "built" in capsys.readouterr().out
    assert (
        tmp_path / "cli" / "test" / "complete" / SYNSETS["lamp"] / "syn_lamp_00002.pcd"
    ).exists()
    with pytest.raises(SystemExit) as e:
        data_main(["build", "--categories", "bicycle"])
    assert e.value.code == 2
    capsys.readouterr()  # argparse's usage and error
    with pytest.raises(SystemExit) as e:
        data_main(["build", "--out", str(tmp_path / "bad"), "--per-category", "2"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.startswith("python -m dpcgjax.data: error: ")
    assert "at least 3" in err


def test_plot_clouds(tmp_path):
    from dpcgjax.viz import plot_clouds

    rng = np.random.default_rng(0)
    clouds = [
        [rng.uniform(-0.5, 0.5, (500, 3)), None],
        [rng.uniform(-0.5, 0.5, (50, 3)), rng.normal(size=(9, 3))],
    ]
    out = plot_clouds(clouds, [["a", ""], ["b", "c"]], tmp_path / "figs" / "grid.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match=r"rows\[0\]\[0\]"):
        plot_clouds([[np.zeros((4, 2))]], None, tmp_path / "x.png")
    with pytest.raises(ValueError, match="same nesting"):
        plot_clouds(clouds, [["a"]], tmp_path / "x.png")


def test_base_manifest_is_as_before(built):
    manifest = json.loads((built / B.MANIFEST).read_text())
    assert manifest == {
        "per_category": 3,
        "seed": 0,
        "categories": list(CATS),
        "n_complete": 16384,
        "views": {"train": 8, "val": 1, "test": 1},
    }


def test_wide_build_adds_lidar_views(tmp_path, monkeypatch):
    from dpcgjax.data.kitti import lidar_partial
    from dpcgjax.data.synthetic import SIZE_M, make_model

    root = B.build(
        tmp_path / "wide",
        per_category=3,
        seed=0,
        workers=1,
        categories=("lamp",),
        progress=False,
        variety="wide",
    )
    manifest = json.loads((root / B.MANIFEST).read_text())
    assert manifest["variety"] == "wide" and manifest["lidar_views"] == B.LIDAR_VIEWS
    assert B.is_built(root, 3, 0, ("lamp",), variety="wide") and not B.is_built(
        root, 3, 0, ("lamp",), "base"
    )
    # train packs 8 depth views and 2 LiDAR views; val and test load their depth view 00 only
    train = read_packed(cache_path(root, "train"))
    assert train.partial_view.tolist() == list(range(10))
    task = B.ModelTask("lamp", 0, "train", 0, "wide")
    mesh, complete = make_model("lamp", task.rng_key, variety="wide")
    lidar = lidar_partial(mesh, np.random.default_rng([*task.rng_key, 2]), SIZE_M["lamp"])
    np.testing.assert_array_equal(train.partial(8), lidar)
    np.testing.assert_array_equal(train.complete[0], complete)
    assert len(train.partial(8)) < len(train.partial(0)) or len(train.partial(9)) < len(
        train.partial(1)
    )
    val_task = B.ModelTask("lamp", 1, "val", 0, "wide")
    assert [p.name for p in B.model_paths(root, val_task)[1]] == ["00.pcd", "01.pcd"]
    assert all(p.exists() for p in B.model_paths(root, val_task)[1])
    assert len(read_packed(cache_path(root, "val"))) == 1
    with pytest.raises(ValueError, match="variety=wide"):
        B.build(root, per_category=3, seed=0, categories=("lamp",), progress=False)
    monkeypatch.setenv(B.ENV_ROOT, str(tmp_path / "synthetic"))
    assert B.default_root("wide") == tmp_path / "synthetic-wide"
    with pytest.raises(ValueError, match="unknown variety"):
        B.plan(3, 0, ("lamp",), "huge")


def test_dataset_gallery(tmp_path):
    from dpcgjax.data.gallery import dataset_gallery

    out = dataset_gallery(
        tmp_path / "g.png", categories=("car",), n_partials=1, variety="wide", n_models=2
    )
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="n_models"):
        dataset_gallery(tmp_path / "g.png", n_models=0)
