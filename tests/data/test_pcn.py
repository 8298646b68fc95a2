"""PCN layout reading, the split file, and the packed cache, on the real PCN.json and a fake
tree."""

import json
import os
import re

import numpy as np
import pytest

from dpcgjax.data import pcn
from dpcgjax.io import read_points, write_points

TRAIN_COUNTS = {
    "airplane": 3795,
    "cabinet": 1322,
    "car": 5677,
    "chair": 5750,
    "lamp": 2068,
    "sofa": 2923,
    "table": 5750,
    "watercraft": 1689,
}
G = 16384


def make_tree(root, n_train=(2, 1), n_val=1, views=8, seed=0, split_file=True):
    """A fake PCN tree (PoinTr layout) of airplanes and cars, written with write_points.

    Returns ``{(split, taxonomy_id, model_id): (complete, {view: partial})}`` of what was written.
    """
    rng = np.random.default_rng(seed)
    taxa = ["02691156", "02958343"]
    written, entries = {}, []
    for t, tid in enumerate(taxa):
        entry = {
            "taxonomy_id": tid,
            "taxonomy_name": pcn.TAXONOMY[tid],
            "train": [],
            "val": [],
            "test": [],
        }
        for split, count, nv in (
            ("train", n_train[t], views),
            ("val", n_val, 1),
            ("test", n_val, 1),
        ):
            for m in range(count):
                mid = f"{split}{t}{m}abc"
                complete = rng.normal(size=(G, 3)).astype(np.float32)
                write_points(root / split / "complete" / tid / f"{mid}.pcd", complete)
                parts = {}
                for v in range(nv):
                    parts[v] = rng.normal(size=(int(rng.integers(40, 90)), 3)).astype(np.float32)
                    write_points(root / split / "partial" / tid / mid / f"{v:02d}.pcd", parts[v])
                written[split, tid, mid] = (complete, parts)
                entry[split].append(mid)
        entries.append(entry)
    if split_file:
        (root / "PCN.json").write_text(json.dumps(entries))
    return written


@pytest.fixture
def tree(tmp_path):
    return tmp_path, make_tree(tmp_path)


def test_real_split_file(data_files):
    entries = pcn.load_split_file(data_files / "pcn_meta" / "PCN.json")
    assert len(entries) == 8
    assert {e["taxonomy_id"]: e["taxonomy_name"] for e in entries} == pcn.TAXONOMY
    assert sum(len(e["train"]) for e in entries) == 28974
    assert {e["taxonomy_name"]: len(e["train"]) for e in entries} == TRAIN_COUNTS
    assert all(len(e["val"]) == 100 and len(e["test"]) == 150 for e in entries)
    assert pcn.CATEGORIES == (
        "airplane",
        "cabinet",
        "car",
        "chair",
        "lamp",
        "sofa",
        "table",
        "watercraft",
    )


def test_taxonomy_agrees_with_synthetic():
    synthetic = pytest.importorskip("dpcgjax.data.synthetic")
    assert tuple(synthetic.CATEGORIES) == pcn.CATEGORIES
    assert {v: k for k, v in synthetic.SYNSETS.items()} == pcn.TAXONOMY


@pytest.mark.parametrize(
    "text, message",
    [
        ("{not json", "not valid JSON"),
        ("{}", "non-empty JSON list"),
        ('[{"taxonomy_name": "car", "train": []}]', "string 'taxonomy_id'"),
        (
            '[{"taxonomy_id": "a", "train": ["x"]}, {"taxonomy_id": "a", "train": []}]',
            "appears twice",
        ),
        ('[{"taxonomy_id": "a", "train": ["x", "x"]}]', "'x' is listed twice in 'train'"),
        ('[{"taxonomy_id": "a", "train": "x"}]', "must be a list of model id strings"),
        ('[{"taxonomy_id": "a"}]', "has none of the split lists"),
    ],
)
def test_bad_split_files(tmp_path, text, message):
    path = tmp_path / "PCN.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=re.escape(message)):
        pcn.load_split_file(path)


def test_iter_pcn_yields_all_8_train_views_and_one_val_view(tree):
    root, written = tree
    train = list(pcn.iter_pcn(root, "train"))
    assert len(train) == 3 * 8
    for s in train:
        complete, parts = written["train", s.taxonomy_id, s.model_id]
        np.testing.assert_array_equal(s.partial, parts[s.view])
        np.testing.assert_array_equal(s.complete, complete)
    assert sorted(s.view for s in train if s.model_id == "train00abc") == list(range(8))
    val = list(pcn.iter_pcn(root, "val"))
    assert [(s.taxonomy_id, s.view) for s in val] == [("02691156", 0), ("02958343", 0)]
    cars = list(pcn.iter_pcn(root, "train", taxonomies=["car"]))
    assert {s.taxonomy_id for s in cars} == {"02958343"} and len(cars) == 8
    assert len(list(pcn.iter_pcn(root, "train", taxonomies=["02691156"]))) == 16


def test_iter_pcn_without_split_file_lists_the_tree(tmp_path):
    written = make_tree(tmp_path, split_file=False)
    got = {(s.taxonomy_id, s.model_id, s.view) for s in pcn.iter_pcn(tmp_path, "train")}
    assert got == {
        (t, m, v) for (sp, t, m), (_, parts) in written.items() if sp == "train" for v in parts
    }


def test_original_pcn_test_layout_and_completion3d_h5(tmp_path):
    rng = np.random.default_rng(1)
    partial, complete = rng.random((30, 3), np.float32), rng.random((G, 3), np.float32)
    write_points(tmp_path / "test" / "partial" / "03001627" / "m1.pcd", partial)
    write_points(tmp_path / "test" / "complete" / "03001627" / "m1.pcd", complete)
    c3d_partial, c3d_gt = rng.random((2048, 3), np.float32), rng.random((2048, 3), np.float32)
    write_points(tmp_path / "val" / "partial" / "04256520" / "s1.h5", c3d_partial)
    write_points(tmp_path / "val" / "gt" / "04256520" / "s1.h5", c3d_gt)
    split = [
        {"taxonomy_id": "03001627", "test": ["m1"]},
        {"taxonomy_id": "04256520", "val": ["s1"]},
    ]
    (tmp_path / "PCN.json").write_text(json.dumps(split))
    (s,) = pcn.iter_pcn(tmp_path, "test")
    np.testing.assert_array_equal(s.partial, partial)
    np.testing.assert_array_equal(s.complete, complete)
    (c,) = pcn.iter_pcn(tmp_path, "val")
    assert (c.taxonomy_id, c.model_id, c.view) == ("04256520", "s1", 0)
    np.testing.assert_array_equal(c.partial, c3d_partial)
    np.testing.assert_array_equal(c.complete, c3d_gt)


def test_iter_pcn_errors(tree):
    root, _ = tree
    with pytest.raises(ValueError, match="unknown split 'training'"):
        next(pcn.iter_pcn(root, "training"))
    with pytest.raises(ValueError, match="unknown taxonomy 'bicycle'"):
        next(pcn.iter_pcn(root, "train", taxonomies=["bicycle"]))
    os.remove(root / "train" / "complete" / "02958343" / "train10abc.pcd")
    with pytest.raises(FileNotFoundError, match="02958343/train10abc"):
        list(pcn.iter_pcn(root, "train"))
    (root / "val" / "partial" / "02691156" / "val00abc" / "00.pcd").write_bytes(
        b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 0\nHEIGHT 1\n"
        b"POINTS 0\nDATA binary\n"
    )
    with pytest.raises(ValueError, match=r"val00abc.00\.pcd: has zero points"):
        list(pcn.iter_pcn(root, "val"))
    for sub in ("partial", "complete"):
        for f in (root / "test" / sub / "02958343").rglob("*.pcd"):
            f.unlink()
        for d in sorted((root / "test" / sub / "02958343").rglob("*"), reverse=True):
            d.rmdir()
        (root / "test" / sub / "02958343").rmdir()
    with pytest.raises(FileNotFoundError, match=r"partial.02958343: taxonomy folder missing \(car"):
        list(pcn.iter_pcn(root, "test"))


def test_pack_and_load_round_trip(tree):
    root, written = tree
    path = pcn.pack_split(root, "train", progress=False)
    assert path == root / "cache" / "train.npz"
    assert sorted(p.name for p in path.parent.iterdir()) == ["train.npz"]  # no temporaries left
    packed = pcn.load_packed(root, "train")
    assert isinstance(packed.complete, np.memmap) and isinstance(packed.partial_points, np.memmap)
    assert len(packed) == 24 and packed.n_models == 3 and packed.complete.shape == (3, G, 3)
    assert packed.partial_offsets.dtype == np.int64 and packed.partial_model.dtype == np.int32
    assert packed.partial_view.dtype == np.int16
    np.testing.assert_array_equal(packed.labels, [0, 0, 2])  # airplane, airplane, car
    for v, sample in enumerate(pcn.iter_pcn(root, "train")):
        m = packed.partial_model[v]
        assert (packed.taxonomy_ids[m], packed.model_ids[m], packed.partial_view[v]) == (
            sample.taxonomy_id,
            sample.model_id,
            sample.view,
        )
        np.testing.assert_array_equal(packed.partial(v), sample.partial)
        np.testing.assert_array_equal(packed.complete[m], sample.complete)
    eager = pcn.load_packed(root, "train", mmap=False)
    assert not isinstance(eager.complete, np.memmap)
    np.testing.assert_array_equal(eager.partial_points, packed.partial_points)
    with pytest.raises(IndexError):
        packed.partial(24)


def test_load_packed_builds_and_refreshes_the_cache(tree):
    root, _ = tree
    assert not (root / "cache" / "val.npz").exists()
    assert len(pcn.load_packed(root, "val", progress=False)) == 2  # built on first use
    # A new split file (one model dropped) makes the cache stale by content and by time.
    entries = json.loads((root / "PCN.json").read_text())
    entries[1]["val"] = []
    (root / "PCN.json").write_text(json.dumps(entries))
    packed = pcn.load_packed(root, "val", progress=False)
    assert len(packed) == 1 and list(packed.taxonomy_ids) == ["02691156"]
    # A separate split file gets its own contents (cache kept apart with `cache=`).
    other = root / "cars.json"
    other.write_text(json.dumps([{"taxonomy_id": "02958343", "val": ["val10abc"]}]))
    cars = pcn.load_packed(root, "val", other, cache=root / "cars_val.npz", progress=False)
    assert list(cars.model_ids) == ["val10abc"]


def test_failed_pack_leaves_nothing(tree):
    root, _ = tree
    os.remove(root / "train" / "partial" / "02958343" / "train10abc" / "03.pcd")
    os.remove(root / "train" / "complete" / "02958343" / "train10abc.pcd")
    with pytest.raises(FileNotFoundError, match="train10abc"):
        pcn.pack_split(root, "train", progress=False)
    assert list((root / "cache").iterdir()) == []


def test_views_follow_the_files_present(tree):
    root, _ = tree
    os.remove(root / "train" / "partial" / "02958343" / "train10abc" / "03.pcd")
    packed = pcn.read_packed(pcn.pack_split(root, "train", progress=False))
    car = packed.partial_model == 2
    assert sorted(packed.partial_view[car].tolist()) == [0, 1, 2, 4, 5, 6, 7]


def test_inconsistent_packed_split_is_refused():
    with pytest.raises(ValueError, match="partial_offsets do not span"):
        pcn.PackedSplit(
            np.zeros((1, 4, 3), np.float32),
            np.zeros((5, 3), np.float32),
            np.array([0, 4]),
            np.array([0], np.int32),
            np.array([0], np.int16),
            np.array(["a"]),
            np.array(["b"]),
        )


def test_read_points_on_real_pcn_tree_file(example_scans, tmp_path):
    # A real PCN scan placed in the layout reads back through the same path.
    real = read_points(example_scans / "car.pcd")
    write_points(tmp_path / "test" / "partial" / "02958343" / "demo" / "00.pcd", real)
    write_points(tmp_path / "test" / "complete" / "02958343" / "demo.pcd", real)
    (sample,) = pcn.iter_pcn(tmp_path, "test")
    assert sample.partial.shape == (1511, 3)
