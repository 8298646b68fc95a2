"""Data parallelism: a step on 2 (forced host) devices equals the single-device step."""

import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent(
    """
    import jax, numpy as np
    assert jax.device_count() == 2, jax.devices()
    from dpcgjax import config as C
    from dpcgjax.train import ed, gan, sharding

    cfg, gcfg = C.preset("tiny")
    rng = np.random.default_rng(0)
    batch = {"partial": rng.uniform(-.4, .4, (4, 128, 3)).astype("f4"),
             "complete": rng.uniform(-.4, .4, (4, 512, 3)).astype("f4")}
    step = ed.make_train_step(cfg)
    single, m1 = step(ed.create_train_state(cfg, jax.random.key(0)), batch)
    mesh = sharding.data_mesh()
    state2 = sharding.replicate(ed.create_train_state(cfg, jax.random.key(0)), mesh)
    sbatch = sharding.shard_batch(batch, mesh)
    compiled = step.lower(state2, sbatch).compile()  # run it too: one compile, not two
    assert "all-reduce" in compiled.as_text()
    double, m2 = compiled(state2, sbatch)
    assert len(double.params["encoder"]) > 0
    for a, b in zip(jax.tree.leaves(single.params), jax.tree.leaves(double.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-4, atol=2e-6)
    np.testing.assert_allclose(float(m1["loss"]), float(m2["loss"]), rtol=1e-5)

    gstep = gan.make_gan_step(gcfg)
    x = rng.normal(size=(gcfg.d_steps, gcfg.batch_size, 128)).astype("f4")
    gb = {"x": x, "y": x + 0.1}
    g1, _ = gstep(gan.create_gan_state(gcfg, 128, jax.random.key(0)), gb)
    gs = sharding.replicate(gan.create_gan_state(gcfg, 128, jax.random.key(0)), mesh)
    gsb = sharding.shard_batch(gb, mesh, axis=1)
    gcompiled = gstep.lower(gs, gsb).compile()
    assert "all-reduce" in gcompiled.as_text()
    g2, _ = gcompiled(gs, gsb)
    for a, b in zip(jax.tree.leaves(g1.g.params), jax.tree.leaves(g2.g.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-4, atol=2e-6)
    print("ok")
    """
)


def test_two_device_step_equals_single_device_step():
    env = dict(
        os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu"
    )
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=600, env=env
    )
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-3000:]
