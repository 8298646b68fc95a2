"""The accelerator paths compile for CUDA, checked on a CPU machine with `jax.export`.

The `paper` preset's ED train step, GAN step and inference function are lowered for "cuda"
with abstract inputs (no compile, no run), with the backends an accelerator picks: the
brute-force kNN chamfer and the pure-JAX training EMD. A host callback cannot be lowered for
cuda (jax raises), and the module is searched for host-side custom calls and transfers, so
anything CPU-only left in these paths fails here.
"""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import export

from dpcgjax import config as C
from dpcgjax.completion import complete_batch
from dpcgjax.train import ed, gan

N_GT = 16384  # PCN's ground-truth size, what the paper preset trains on (n_gt=None)
# Custom-call targets that run on (or call back to) the host: never allowed in a GPU module.
HOST_ONLY = re.compile(r"callback|cpu|lapack|ducc|host", re.IGNORECASE)
HOST_OPS = ("stablehlo.send", "stablehlo.recv", "stablehlo.infeed", "stablehlo.outfeed")


def _f32(*shape):
    return jax.ShapeDtypeStruct(shape, jnp.float32)


def _assert_device_only(exp: export.Exported, platforms: tuple[str, ...]) -> None:
    assert exp.platforms == platforms
    assert not exp.ordered_effects and not exp.unordered_effects
    text = exp.mlir_module()
    targets = set(re.findall(r"custom_call @([\w.]+)", text))
    assert not {t for t in targets if HOST_ONLY.search(t)}, targets
    assert not [op for op in HOST_OPS if op in text]


@pytest.fixture(scope="module")
def paper():
    ed_cfg, gan_cfg = C.preset("paper")
    ed_state = jax.eval_shape(lambda: ed.create_train_state(ed_cfg, jax.random.key(0)))
    dim = ed_cfg.model.gfv_dim
    gan_state = jax.eval_shape(lambda: gan.create_gan_state(gan_cfg, dim, jax.random.key(0)))
    return ed_cfg, gan_cfg, ed_state, gan_state


def _ed_batch(cfg: C.EDConfig) -> dict:
    b = cfg.batch_size
    return {"partial": _f32(b, cfg.data.n_input, 3), "complete": _f32(b, cfg.n_gt or N_GT, 3)}


def test_ed_train_step_exports_for_cuda(paper):
    cfg, _, state, _ = paper
    step = ed.make_train_step(cfg, knn_backend="brute")
    exp = export.export(step, platforms=("cuda",))(state, _ed_batch(cfg))
    _assert_device_only(exp, ("cuda",))
    assert [a.shape for a in exp.in_avals[-2:]] == [(24, 16384, 3), (24, 2048, 3)]


def test_a_host_callback_fails_the_export():
    """The check is live: the CPU default (cKDTree through a host callback) cannot go to cuda."""
    cfg, _ = C.preset("tiny")
    state = jax.eval_shape(lambda: ed.create_train_state(cfg, jax.random.key(0)))
    step = ed.make_train_step(cfg, knn_backend="kdtree")
    with pytest.raises(ValueError, match="lowering platform cuda"):
        export.export(step, platforms=("cuda",))(state, _ed_batch(cfg))


def test_gan_step_exports_for_cuda(paper):
    ed_cfg, cfg, _, state = paper
    feats = _f32(cfg.d_steps, cfg.batch_size, ed_cfg.model.gfv_dim)
    step = gan.make_gan_step(cfg)
    exp = export.export(step, platforms=("cuda",))(state, {"x": feats, "y": feats})
    _assert_device_only(exp, ("cuda",))


@pytest.mark.parametrize("with_gan", [False, True], ids=["ndpc", "dpcg"])
def test_inference_exports_for_cpu_and_cuda(paper, with_gan):
    ed_cfg, gan_cfg, ed_state, gan_state = paper
    g_params = gan_state.g.params if with_gan else None
    points = _f32(8, ed_cfg.data.n_input, 3)
    exp = export.export(complete_batch, platforms=("cpu", "cuda"))(
        ed_state.params, g_params, points, model_cfg=ed_cfg.model, gan_cfg=gan_cfg
    )
    _assert_device_only(exp, ("cpu", "cuda"))
    # coarse, dense, gfv
    assert [a.shape for a in exp.out_avals] == [(8, 1024, 3), (8, 16384, 3), (8, 1024)]


def test_exported_inference_runs_like_the_function():
    """The cpu half of a two-platform export, run, gives complete_batch's numbers (tiny sizes:
    this one compiles)."""
    cfg, _ = C.preset("tiny")
    params = jax.jit(ed.create_train_state, static_argnums=0)(cfg, jax.random.key(0)).params
    points = np.random.default_rng(0).uniform(-0.4, 0.4, (2, cfg.data.n_input, 3)).astype("f4")
    exported = export.export(complete_batch, platforms=("cpu", "cuda"))
    exp = exported(params, None, points, model_cfg=cfg.model)
    got = exp.call(params, None, points)
    want = complete_batch(params, None, points, model_cfg=cfg.model)
    np.testing.assert_allclose(
        np.asarray(got["dense"]), np.asarray(want["dense"]), rtol=1e-5, atol=1e-6
    )
