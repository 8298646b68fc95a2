"""The PyTorch reference of the benchmark: same function as the JAX model, correct losses.

References: the JAX AutoEncoder with the same parameters, scipy's cKDTree (chamfer) and
linear_sum_assignment (EMD), finite differences (the torch gradient of the chamfer).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

torch = pytest.importorskip("torch")

from benchmarks import torch_reference as T
from dpcgjax import config as C
from dpcgjax.models.autoencoder import AutoEncoder, init_autoencoder


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    # Small ops: OpenMP threads only add barriers, and stall when other processes hold the cores.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def tiny():
    ed, _ = C.preset("tiny")
    params = init_autoencoder(ed.model, jax.random.key(0), ed.data.n_input)
    # gamma starts at 0, which would hide the attention branch; make it count.
    params["encoder"]["attention"]["gamma"] = jnp.asarray(0.7)
    return ed, params


def _clouds(shape, seed):
    return np.random.default_rng(seed).uniform(-0.5, 0.5, shape).astype(np.float32)


def test_forward_matches_jax_model(tiny):
    ed, params = tiny
    x = _clouds((3, ed.data.n_input, 3), 0)
    ref = AutoEncoder(ed.model).apply({"params": params}, x)
    model = T.load_jax_params(T.NDPC(ed.model), params)
    with torch.no_grad():
        out = model(torch.from_numpy(x))
    for key in ("gfv", "coarse", "dense"):
        np.testing.assert_allclose(
            out[key].numpy(), np.asarray(ref[key]), atol=2e-5, rtol=1e-4, err_msg=key
        )


def test_load_rejects_other_config(tiny):
    ed, params = tiny
    other = C.ModelConfig(**{**C.to_dict(ed.model), "fold_mlp": (16, 16)})
    with pytest.raises(ValueError, match="do not fit"):
        T.load_jax_params(T.NDPC(other), params)


def test_only_ndpc_decoder():
    with pytest.raises(ValueError, match="ndpc"):
        T.NDPC(C.ModelConfig(decoder="pcn"))


def _chamfer_ckdtree(x, y):
    return np.array(
        [cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean() for a, b in zip(x, y)]
    )


@pytest.mark.parametrize("pair_entries", [T.CHAMFER_PAIR_ENTRIES, 16])
def test_chamfer_matches_ckdtree(monkeypatch, pair_entries):
    # 16 entries forces the per-pair path.
    monkeypatch.setattr(T, "CHAMFER_PAIR_ENTRIES", pair_entries)
    x, y = _clouds((2, 50, 3), 1), _clouds((2, 70, 3), 2)
    got = T.chamfer(torch.from_numpy(x), torch.from_numpy(y)).numpy()
    np.testing.assert_allclose(got, _chamfer_ckdtree(x, y), rtol=1e-5)


def test_chamfer_gradient_paths_agree_with_finite_differences(monkeypatch):
    x = torch.tensor(_clouds((2, 20, 3), 3), dtype=torch.float64, requires_grad=True)
    y = torch.tensor(_clouds((2, 30, 3), 4), dtype=torch.float64)
    (g_dense,) = torch.autograd.grad(T.chamfer(x, y).sum(), x)
    monkeypatch.setattr(T, "CHAMFER_PAIR_ENTRIES", 1)
    (g_pairs,) = torch.autograd.grad(T.chamfer(x, y).sum(), x)
    np.testing.assert_allclose(g_pairs.numpy(), g_dense.numpy(), atol=1e-12)
    h, x0 = 1e-6, x.detach().clone()
    for idx in [(0, 0, 0), (1, 7, 2), (0, 19, 1)]:
        xp, xm = x0.clone(), x0.clone()
        xp[idx] += h
        xm[idx] -= h
        fd = (T.chamfer(xp, y).sum() - T.chamfer(xm, y).sum()) / (2 * h)
        assert float(g_dense[idx]) == pytest.approx(float(fd), rel=1e-5, abs=1e-8)


def test_sinkhorn_emd_converges_to_exact_assignment():
    x, y = _clouds((2, 48, 3), 5), _clouds((2, 48, 3), 6)
    exact = [cdist(a, b)[linear_sum_assignment(cdist(a, b))].mean() for a, b in zip(x, y)]
    got = T.sinkhorn_emd(torch.from_numpy(x), torch.from_numpy(y), iters=500, eps=0.005).numpy()
    np.testing.assert_allclose(got, exact, rtol=5e-3)
    # The benchmark's 20 iterations at eps 0.05: an entropic overestimate, within 25 %.
    short = T.sinkhorn_emd(torch.from_numpy(x), torch.from_numpy(y)).numpy()
    assert np.all(short > np.array(exact)) and np.all(short < 1.25 * np.array(exact))


def test_trainer_step_lowers_the_loss(tiny):
    ed, _ = tiny
    trainer = T.Trainer(ed.model, lr=1e-3)
    partial, complete = _clouds((2, ed.data.n_input, 3), 7), _clouds((2, 256, 3), 8)
    losses = [trainer.step(partial, complete) for _ in range(8)]
    assert np.isfinite(losses).all() and losses[-1] < losses[0]
    assert trainer.complete(partial).shape == (2, ed.model.n_dense, 3)
