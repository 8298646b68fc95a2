"""The long-training recipe: warm-up + cosine schedule, --init-from, augmentation in the stream."""

import dataclasses
import pathlib
from unittest import mock

import jax
import numpy as np
import pytest

from dpcgjax import config as C
from dpcgjax.data.pcn import load_packed
from dpcgjax.train import ed, loop


def _schedule(cfg: C.EDConfig):
    """The learning-rate schedule that `ed.create_train_state` builds for cfg."""
    small = dataclasses.replace(cfg, model=C.preset("tiny")[0].model)  # the same fields, fast
    with mock.patch.object(loop, "lr_schedule", wraps=loop.lr_schedule) as spy:
        ed.create_train_state(small, jax.random.key(0))
    (call,) = spy.call_args_list
    return loop.lr_schedule(*call.args, **call.kwargs)


def test_cosine_schedule_warms_up_then_decays():
    cfg = dataclasses.replace(
        C.preset("cpu")[0],
        lr=1e-3,
        lr_kind="cosine",
        warmup_steps=10,
        lr_decay_steps=110,
        lr_min=1e-5,
    )
    sched = _schedule(cfg)
    assert float(sched(0)) == pytest.approx(0.0)
    assert float(sched(5)) == pytest.approx(5e-4)
    assert float(sched(10)) == pytest.approx(1e-3)
    assert float(sched(60)) == pytest.approx(1e-5 + (1e-3 - 1e-5) / 2, rel=1e-4)  # half way
    assert float(sched(110)) == pytest.approx(1e-5)


def test_default_schedule_is_unchanged():
    cfg = C.preset("cpu")[0]
    sched = _schedule(cfg)
    assert float(sched(449)) == pytest.approx(3e-4)
    assert float(sched(450)) == pytest.approx(3e-4 * 0.7)


def test_unknown_lr_kind_is_refused():
    with pytest.raises(ValueError, match="lr_kind"):
        dataclasses.replace(C.preset("cpu")[0], lr_kind="linear")


def test_config_round_trip_keeps_augment():
    cfg = C.preset("cpu-long")[0]
    import json

    back = C.from_dict(C.EDConfig, json.loads(C.dumps(cfg)))
    assert back == cfg and back.augment.enabled


def test_init_from_a_run_starts_from_its_parameters(tmp_path, tiny_ed_cfg, tiny_ed_run):
    trained, _ = ed.load_ed(tiny_ed_run)
    cfg = dataclasses.replace(tiny_ed_cfg, init_from=str(tiny_ed_run), num_steps=0)
    fresh = ed.create_train_state(cfg, jax.random.key(cfg.seed))
    got = ed.init_params(cfg.init_from, fresh.params)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(trained)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not all(
        np.array_equal(a, b)
        for a, b in zip(jax.tree.leaves(fresh.params), jax.tree.leaves(trained))
    )


def test_init_from_another_model_is_refused(tiny_ed_cfg, tiny_ed_run):
    other = dataclasses.replace(
        tiny_ed_cfg, model=dataclasses.replace(tiny_ed_cfg.model, n_coarse=16)
    )
    fresh = ed.create_train_state(other, jax.random.key(0))
    with pytest.raises(ValueError, match="another model"):
        ed.init_params(str(tiny_ed_run), fresh.params)


def test_new_run_from_init_from_trains_and_resumes_past_it(tmp_path, tiny_ed_cfg, tiny_ed_run):
    """A run started with init_from begins at step 0 from those parameters; a re-run resumes
    its own checkpoint instead of loading them again."""
    cfg = dataclasses.replace(
        tiny_ed_cfg, init_from=str(tiny_ed_run), num_steps=4, eval_every=4, ckpt_every=2
    )
    ed.train_and_evaluate(dataclasses.replace(cfg, num_steps=2), tmp_path)
    after2, _ = ed.load_ed(tmp_path, which="latest")
    ed.train_and_evaluate(cfg, tmp_path)
    after4, _ = ed.load_ed(tmp_path, which="latest")
    assert any(
        not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(after2), jax.tree.leaves(after4))
    )


def test_augmented_stream_is_deterministic_by_step(tiny_ed_cfg):
    cfg = dataclasses.replace(tiny_ed_cfg, augment=C.AugmentConfig(enabled=True))
    train = load_packed(ed.resolve_data(cfg), "train")
    a = ed.batches_from(train, cfg, 0)
    first = [next(a) for _ in range(3)]
    b = ed.batches_from(train, cfg, 2)  # resumed at step 2
    np.testing.assert_array_equal(next(b)["partial"], first[2]["partial"])
    plain = next(ed.batches_from(train, tiny_ed_cfg, 0))
    assert not np.array_equal(plain["complete"], first[0]["complete"])


def test_command_line_overrides_reach_the_config():
    args = ed.parse_args(
        [
            "--config",
            "cpu-long",
            "--steps",
            "700",
            "--lr-decay-steps",
            "700",
            "--init-from",
            "runs/x",
            "--data",
            "data/other",
        ]
    )
    cfg = ed.config_from_args(args)
    assert (cfg.num_steps, cfg.lr_decay_steps, cfg.init_from, cfg.data.root) == (
        700,
        700,
        "runs/x",
        str(pathlib.Path("data/other").absolute()),  # absolute: a run started elsewhere finds it
    )
    base = ed.config_from_args(ed.parse_args(["--config", "cpu-long"]))
    assert (base.num_steps, base.lr_decay_steps) == (4_000, 4_000)
    # the cosine then ends at the overridden step
    assert float(_schedule(cfg)(700)) == pytest.approx(cfg.lr_min)


def test_time_limit_ends_a_run_that_the_same_call_continues(tmp_path, tiny_ed_cfg, tiny_ed_run):
    """A spent time limit stops after one step, evaluated and saved; the next call goes on to
    the same parameters as one straight run."""
    first = ed.train_and_evaluate(tiny_ed_cfg, tmp_path, time_limit_s=0.0)
    assert first["step"] == 1 and first["stopped"].endswith("at step 1")
    rows = loop.read_metrics(tmp_path / "metrics.jsonl")
    assert [r["step"] for r in rows if r["split"] == "val"] == [1]
    last = ed.train_and_evaluate(tiny_ed_cfg, tmp_path)
    assert last["step"] == tiny_ed_cfg.num_steps and "stopped" not in last
    resumed, _ = ed.load_ed(tmp_path, which="latest")
    straight, _ = ed.load_ed(tiny_ed_run, which="latest")
    for a, b in zip(jax.tree.leaves(resumed), jax.tree.leaves(straight)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_max_minutes_must_be_positive():
    assert ed.parse_args(["--max-minutes", "1.5"]).max_minutes == 1.5
    with pytest.raises(SystemExit):
        ed.parse_args(["--max-minutes", "0"])


def test_train_grid_folds_a_fresh_subset_each_step_and_trains(tiny_ed_cfg):
    cfg = dataclasses.replace(tiny_ed_cfg, train_grid=1)
    gg = cfg.model.grid_size**2
    picks = {tuple(np.asarray(ed.train_grid_idx(cfg, jax.random.key(s)))) for s in range(20)}
    assert all(len(p) == 1 and 0 <= p[0] < gg for p in picks) and len(picks) > 1
    assert ed.train_grid_idx(tiny_ed_cfg, jax.random.key(0)) is None
    args = ed.parse_args(["--config", "cpu-long", "--train-grid", "4", "--lr", "5e-5"])
    assert (ed.config_from_args(args).train_grid, ed.config_from_args(args).lr) == (4, 5e-5)
    args = ed.parse_args(["--config", "cpu-long", "--batch-size", "8"])
    assert ed.config_from_args(args).batch_size == 8
    with pytest.raises(SystemExit):
        ed.parse_args(["--lr", "0"])
    packed = load_packed(ed.resolve_data(cfg), "train")
    batch = next(ed.batches_from(packed, cfg, 0))
    state = ed.create_train_state(cfg, jax.random.key(0))
    _, full = ed.make_train_step(tiny_ed_cfg)(state, batch)
    state = ed.create_train_state(cfg, jax.random.key(0))
    _, sub = ed.make_train_step(cfg)(state, batch)
    # the same coarse EMD; the dense CD sees 1 / g^2 of the points
    assert float(sub["emd_coarse"]) == pytest.approx(float(full["emd_coarse"]), rel=1e-5)
    assert np.isfinite(float(sub["cd_dense"])) and float(sub["cd_dense"]) != float(full["cd_dense"])


def test_alpha_flag_sets_a_constant_weight_and_schedules_stay_consistent():
    cfg = ed.config_from_args(ed.parse_args(["--config", "cpu", "--alpha", "4"]))
    schedule = ed.alpha_schedule(cfg)
    assert [float(schedule(s)) for s in (0, 150, 10**6)] == [4.0, 4.0, 4.0]
    paper = ed.alpha_schedule(C.preset("cpu")[0])  # the preset's steps are untouched without it
    assert [float(paper(s)) for s in (0, 150, 300, 450)] == pytest.approx([0.01, 0.1, 0.5, 1.0])
    with pytest.raises(SystemExit):
        ed.parse_args(["--alpha", "-1"])
    with pytest.raises(ValueError, match="one value more"):
        dataclasses.replace(cfg, alpha_boundaries=(10,), alpha_values=(1.0,))


def test_mask_prob_flag_sets_the_augmentation_and_refuses_bad_values(capsys):
    cfg = ed.config_from_args(ed.parse_args(["--config", "cpu-fast", "--mask-prob", "0.25"]))
    base = C.preset("cpu-fast")[0]
    assert cfg.augment.mask_prob == 0.25
    assert dataclasses.replace(cfg, augment=base.augment) == base
    parser = ed.build_parser()
    for argv, says in (
        (["--config", "cpu-fast", "--mask-prob", "2"], "mask_prob must be in [0, 1]"),
        (["--config", "cpu", "--mask-prob", "0.2"], "trains without augmentation"),
    ):
        with pytest.raises(SystemExit):
            ed.config_from_args(parser.parse_args(argv), parser)
        assert says in capsys.readouterr().err
