"""The classifier of Table VII: training on the tiny synthetic build, inference helpers, reload."""

import dataclasses

import jax
import numpy as np
import pytest

from dpcgjax.data.pcn import load_packed
from dpcgjax.train import classifier as clf
from dpcgjax.train import loop


@pytest.fixture(scope="module")
def tiny_run(tiny_root, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("classifier-tiny")
    params, metrics = clf.train_classifier(clf.preset("tiny"), tiny_root, workdir)
    return workdir, params, metrics


def test_tiny_classifier_learns_the_train_clouds(tiny_root, tiny_run):
    _, params, metrics = tiny_run
    assert metrics["step"] == clf.preset("tiny").steps and not metrics["reloaded"]
    train = load_packed(tiny_root, "train", progress=False)
    assert sorted(set(train.labels.tolist())) == [0, 3, 6]  # airplane, chair, table
    # 8 fresh random subsets of each training cloud (other draws than training saw); chance is 1/3
    clouds, labels = list(train.complete) * 8, np.tile(train.labels, 8)
    acc = clf.accuracy(params, clouds, labels, n_points=256, batch_size=8, seed=123)
    assert acc > 0.9
    assert np.isfinite(metrics["train_loss"]) and metrics["eval_accuracy"] is not None


def test_finished_run_reloads_without_training(tiny_root, tiny_run):
    workdir, params, metrics = tiny_run
    with loop.count_compilations() as names:
        again, m2 = clf.train_classifier(clf.preset("tiny"), tiny_root, workdir)
    assert m2["reloaded"] and m2["step"] == metrics["step"]
    assert not [n for n in names if "train_step" in n]
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(again)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    loaded, cfg = clf.load_classifier(workdir)
    assert cfg == clf.preset("tiny")
    np.testing.assert_array_equal(
        np.asarray(loaded["logits"]["kernel"]), np.asarray(params["logits"]["kernel"])
    )
    other = dataclasses.replace(clf.preset("tiny"), lr=1e-4)
    with pytest.raises(ValueError, match="another config"):
        clf.train_classifier(other, tiny_root, workdir)


def test_time_limit_ends_a_run_that_the_next_call_finishes(tiny_root, tiny_run, tmp_path):
    """A spent time limit stops after one step, evaluated and saved; the next call goes on to
    the parameters of one straight run (and is not taken for a finished one)."""
    cfg = clf.preset("tiny")
    _, first = clf.train_classifier(cfg, tiny_root, tmp_path, time_limit_s=0.0)
    assert first["step"] == 1 and first["stopped"].endswith("at step 1")
    assert not first["reloaded"]
    rows = loop.read_metrics(tmp_path / "metrics.jsonl")
    assert [r["step"] for r in rows if r["split"] == "val"] == [1]
    params, last = clf.train_classifier(cfg, tiny_root, tmp_path)
    assert last["step"] == cfg.steps and "stopped" not in last and not last["reloaded"]
    _, straight, _ = tiny_run
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(straight)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_train_step_compiles_once_and_runs_are_deterministic(tiny_root):
    cfg = dataclasses.replace(clf.preset("tiny"), dropout_rate=0.3)
    train = load_packed(tiny_root, "train", progress=False)
    models = clf.training_models(train)
    batches = [clf.batch_at(train, models, cfg, s) for s in range(3)]
    assert batches[0]["points"].shape == (cfg.batch_size, cfg.n_points, 3)
    np.testing.assert_array_equal(
        clf.batch_at(train, models, cfg, 1)["points"], batches[1]["points"]
    )
    assert not np.array_equal(batches[0]["points"], batches[1]["points"])

    def run():
        state = clf.create_train_state(cfg, jax.random.key(cfg.seed))
        step = clf.make_train_step(cfg)
        with loop.count_compilations() as names:
            for b in batches:
                state, metrics = step(state, b)
        assert [n for n in names if "train_step" in n] == ["jit(train_step)"]
        return state.params, metrics

    (p1, m1), (p2, _) = run(), run()
    assert np.isfinite(float(m1["loss"]))
    for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(p2)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_predict_labels_takes_clouds_of_any_size(tiny_run):
    _, params, _ = tiny_run
    rng = np.random.default_rng(0)
    clouds = [rng.normal(size=(n, 3)).astype(np.float32) for n in (40, 3000, 256, 700, 5)]
    labels = clf.predict_labels(params, clouds, n_points=256, batch_size=2)
    assert labels.shape == (5,) and labels.dtype.kind == "i"
    # batching (and the padded last batch) changes nothing
    logits_small = clf.predict_logits(params, clouds, n_points=256, batch_size=2)
    logits_one = clf.predict_logits(params, clouds, n_points=256, batch_size=32)
    np.testing.assert_allclose(logits_small, logits_one, rtol=1e-5, atol=1e-5)
    same = np.stack([c[:256] for c in clouds[1:3]])  # an array [K, N, 3] is accepted too
    np.testing.assert_array_equal(
        clf.predict_labels(params, same, n_points=256),
        clf.predict_labels(params, list(same), n_points=256),
    )


def test_bad_inputs_raise_value_errors(tiny_run, tiny_root, tmp_path):
    _, params, _ = tiny_run
    cloud = np.zeros((10, 3), np.float32)
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        clf.predict_labels(params, [np.zeros((10, 2))])
    with pytest.raises(ValueError, match="no clouds"):
        clf.predict_labels(params, [])
    with pytest.raises(ValueError, match=r"\[K, N, 3\]"):
        clf.predict_labels(params, np.zeros((10, 3)))
    with pytest.raises(ValueError, match="one label per cloud"):
        clf.accuracy(params, [cloud, cloud], np.zeros(3))
    with pytest.raises(ValueError, match="not PointNetClassifier parameters"):
        clf.predict_labels({"w": np.zeros(3)}, [cloud])
    with pytest.raises(ValueError, match="positive integers"):
        clf.ClassifierConfig(n_points=0)
    with pytest.raises(ValueError, match="unknown classifier preset"):
        clf.preset("huge")
    with pytest.raises(FileNotFoundError):
        clf.train_classifier(clf.preset("tiny"), tmp_path / "nowhere", tmp_path / "run")


def test_confusion_matrix_counts_pairs():
    labels = np.array([0, 0, 1, 2, 2, 2])
    predicted = np.array([0, 1, 1, 2, 0, 2])
    cm = clf.confusion_matrix(labels, predicted, n_classes=3)
    np.testing.assert_array_equal(cm, [[1, 1, 0], [0, 1, 0], [1, 0, 2]])
    assert cm.sum() == 6 and np.trace(cm) == 4
    with pytest.raises(ValueError, match=r"\[0, 3\)"):
        clf.confusion_matrix(labels, predicted + 1, n_classes=3)
