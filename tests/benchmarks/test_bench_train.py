"""Helpers of benchmarks.bench_train: the hand FLOP count against XLA's, the case configs,
the inputs, the target checks and one real step of the timed train step on `tiny`."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import bench_train as B
from dpcgjax import config as C
from dpcgjax.models.autoencoder import AutoEncoder


def _xla_forward_flops(cfg: C.ModelConfig, batch: int, n: int) -> float:
    x = jnp.zeros((batch, n, 3), jnp.float32)
    params = jax.eval_shape(lambda: AutoEncoder(cfg).init(jax.random.key(0), x[:1])["params"])
    fwd = jax.jit(lambda p, x: AutoEncoder(cfg).apply({"params": p}, x))
    return B.xla_flops(fwd.lower(params, x).compile())


@pytest.mark.parametrize("attention", [True, False])
def test_forward_flops_match_xla_cost_analysis(attention):
    ed, _ = C.preset("tiny")
    cfg = dataclasses.replace(ed.model, attention=attention, grid_size=3)
    hand = B.forward_matmul_flops(cfg, 3, 96)
    xla = _xla_forward_flops(cfg, 3, 96)
    # XLA also counts the elementwise work (bias, ReLU, softmax), a few percent on top.
    assert hand <= xla <= 1.08 * hand


def test_half_width_case():
    paper, _ = C.preset("paper")
    half = B.half_width(paper)
    m = half.model
    assert (m.n_coarse, m.n_dense, half.data.n_input, half.batch_size, half.n_gt) == (
        512,
        2048,
        1024,
        16,
        2048,
    )
    assert m.enc_mlp2 == (256, 512) and m.fold_mlp == (256, 256) and m.local_mlp == (32, 64, 128)
    assert m.gfv_dim == paper.model.gfv_dim // 2


def test_make_batch_partials_lie_on_their_complete_cloud():
    batch = B.make_batch(2, 100, 300, seed=0)
    assert batch["partial"].shape == (2, 100, 3) and batch["complete"].shape == (2, 300, 3)
    assert batch["partial"].dtype == np.float32
    for p, c in zip(batch["partial"], batch["complete"]):
        d = np.linalg.norm(p[:, None] - c[None], axis=-1).min(axis=1)
        assert d.max() == 0.0
    assert np.abs(batch["complete"]).max() <= 0.45 + 1e-6


def test_targets_met_and_missed():
    res = {
        "train": [
            dict(case="paper", mfu_xla=0.1, mfu_model=0.5, samples_per_s=2.0, step_min_s=1.0)
        ],
        "torch": [
            dict(case="paper", threads=1, samples_per_s=0.5, step_min_s=6.0),
            dict(case="paper", threads=2, samples_per_s=0.25, step_min_s=5.0),
        ],
        "inference": [
            dict(case="paper", batch=1, model="ED", time_s=0.4),
            dict(case="cpu", batch=8, model="ED", time_s=9),
        ],
    }
    checks = B.targets(res)
    assert not checks["paper_mfu_xla"]["met"] and checks["paper_mfu_model"]["met"]
    speedup = checks["torch_speedup_paper"]  # against the faster torch thread count
    assert (speedup["value"], speedup["torch_threads"], speedup["by_fastest_steps"]) == (
        4.0,
        1,
        5.0,
    )
    assert not speedup["met"]
    assert checks["completion_16384_ED_s"]["met"] and len(checks) == 4


def test_jax_step_runs_the_real_train_step():
    ed, _ = C.preset("tiny")
    batch = B.make_batch(ed.batch_size, ed.data.n_input, ed.n_gt, seed=0)
    step = B.JaxStep(ed, batch)  # compiles and runs one warm-up step
    before = jax.tree.map(np.asarray, step.state.params)
    step()
    assert int(step.state.step) == 2
    changed = jax.tree.map(
        lambda a, b: not np.array_equal(a, np.asarray(b)), before, step.state.params
    )
    assert all(jax.tree.leaves(changed))
    rec = B.step_record("tiny", step, [0.5, 0.25, 1.0], peak=1e9)
    assert rec["samples_per_s"] == ed.batch_size / 0.5 and rec["flops_xla"] > 0
    assert rec["flops_model"] == 3 * B.forward_matmul_flops(
        ed.model, ed.batch_size, ed.data.n_input
    )
    assert rec["mfu_model"] == pytest.approx(rec["flops_model"] / 0.5 / 1e9)


def test_profile_times_every_part_of_the_step():
    ed, _ = C.preset("tiny")
    prof = B.profile_step(ed, ed.batch_size, reps=1)
    assert set(prof) == {
        "encoder",
        "  of it: attention",
        "decoder",
        "  of it: local",
        "  of it: fold",
        "emd_coarse",
        "chamfer_dense",
        "adam",
    }
    assert all(p["time_s"] > 0 for p in prof.values())
    assert prof["decoder"]["flops_xla"] > 0 and prof["encoder"]["flops_xla"] > 0


def test_vs_torch_records_and_report():
    pytest.importorskip("torch")
    ed, _ = C.preset("tiny")
    peak = B.Peak(quick=True)
    recs = B.bench_vs_torch("tiny", ed, rounds=1, jax_per_round=1, peak=peak, issue=None)
    assert [r["framework"] for r in recs] == ["jax"] + ["torch"] * (len(recs) - 1)
    assert {r["threads"] for r in recs[1:]} == {1, max(1, __import__("os").cpu_count())}
    res = dict(
        train=[recs[0]],
        torch=recs[1:],
        inference=[],
        notes=["n"],
        peak_flops=peak.value,
        peak_samples=peak.samples,
        profile={},
    )
    res["checks"] = B.targets(res)
    assert "torch_speedup_tiny" in res["checks"]
    report = B.format_report(res)
    assert "torch_speedup_tiny" in report and "tiny" in report


def test_the_cpu_step_starts_from_the_shipped_weights():
    from dpcgjax.api import WEIGHTS_DIR, load_weights

    params = B.shipped_params("cpu")
    want = load_weights(WEIGHTS_DIR / "cpu.npz")[0]
    leaf, ref = jax.tree.leaves(params)[0], jax.tree.leaves(want)[0]
    assert leaf.dtype == np.float32
    np.testing.assert_array_equal(np.asarray(leaf), np.asarray(ref, np.float32))
    assert B.shipped_params("paper") is None
    assert len(B.load_average()) == 3
