"""Two real processes on the loopback address, one CPU device each, run the tiny ED and GAN
pipelines' steps (their data streams, `sharding`, the jitted steps, orbax checkpoints) and
must match one process on the same global batches."""

import dataclasses
import json
import os
import pathlib
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

from dpcgjax import config as C
from dpcgjax.data.pcn import load_packed
from dpcgjax.data.pipeline import batch_iterator
from dpcgjax.train import ed, gan, loop, sharding

REPO = pathlib.Path(__file__).resolve().parents[2]
ED_STEPS, GAN_STEPS = 3, 2
TIMEOUT_S = 600  # the whole pair, start to finish; a hung peer fails the test here
WORKER = """
import sys
import jax
jax.config.update("jax_disable_most_optimizations", True)
from dpcgjax.train import sharding
sharding.initialize(True, timeout_s=120)  # JAX_COORDINATOR_ADDRESS etc. come from the env
assert (jax.process_count(), jax.local_device_count()) == (2, 1), jax.devices()
from tests.train.test_multiprocess import run_pipelines
run_pipelines(sys.argv[1], sys.argv[2])
print("ok")
"""


def run_pipelines(root: str, out: str) -> None:
    """A few steps of the tiny ED and GAN pipelines on every device of every process, the way
    `train_and_evaluate` builds them; writes `out`/{ed,gan} checkpoints and, on process 0,
    `out`/result.json (losses) and `out`/params.npz (final parameters)."""
    out = pathlib.Path(out)
    ed_cfg, gan_cfg = C.preset("tiny")
    ed_cfg = dataclasses.replace(ed_cfg, data=dataclasses.replace(ed_cfg.data, root=root))
    mesh = sharding.data_mesh()

    # Jitted inits: the same parameters as the eager ones, in a third of the CPU time.
    init = jax.jit(ed.create_train_state, static_argnums=0)(ed_cfg, jax.random.key(ed_cfg.seed))
    state = sharding.replicate(init, mesh)
    step = ed.make_train_step(ed_cfg)
    batches = ed.batches_from(load_packed(root, "train"), ed_cfg, 0)
    ed_loss = []
    for i in range(ED_STEPS):
        batch = next(batches)
        sharded = sharding.shard_batch(batch, mesh)
        if i == 0:
            _check_split(batch, sharded, mesh, axis=0)
        state, m = step(state, sharded)
        ed_loss.append(float(m["loss"]))
    _save(out / "ed", ED_STEPS, state)

    dim = ed_cfg.model.gfv_dim
    x = np.random.default_rng(0).normal(size=(64, dim)).astype(np.float32)
    y = x + np.random.default_rng(1).normal(scale=0.1, size=x.shape).astype(np.float32)
    gan_init = jax.jit(gan.create_gan_state, static_argnums=(0, 1))
    ginit = gan_init(gan_cfg, dim, jax.random.key(gan_cfg.seed))
    gstate = sharding.replicate(ginit, mesh)
    gstep, gbatches = gan.make_gan_step(gan_cfg), gan.gan_batches(x, y, gan_cfg, 0)
    gan_loss = []
    for i in range(GAN_STEPS):
        batch = next(gbatches)
        sharded = sharding.shard_batch(batch, mesh, axis=1)
        if i == 0:
            _check_split(batch, sharded, mesh, axis=1)
        gstate, m = gstep(gstate, sharded)
        gan_loss.append([float(m["loss_d"]), float(m["loss_g"])])
    _save(out / "gan", GAN_STEPS, gstate)

    if jax.process_index() == 0:
        (out / "result.json").write_text(json.dumps({"ed": ed_loss, "gan": gan_loss}))
        leaves = jax.tree.leaves((state.params, gstate.g.params, gstate.d.params))
        np.savez(out / "params.npz", *[np.asarray(a) for a in leaves])


def _check_split(batch: dict, sharded: dict, mesh, axis: int) -> None:
    """This process's devices hold exactly its `local_rows`, and all processes together hold
    the global batch: no row twice, none lost."""
    from jax.experimental import multihost_utils

    for key, full in batch.items():
        rows = sharding.local_rows(full.shape[axis], mesh)
        shards = sorted(sharded[key].addressable_shards, key=lambda s: s.index[axis].start)
        mine = np.concatenate([np.asarray(s.data) for s in shards], axis=axis)
        np.testing.assert_array_equal(mine, np.take(full, rows, axis=axis))
        gathered = multihost_utils.process_allgather(sharded[key], tiled=True)
        np.testing.assert_array_equal(gathered, full)


def _save(workdir: pathlib.Path, step: int, state) -> None:
    ckpts = loop.Checkpoints(workdir, keep=1)
    ckpts.save(step, state, {"kind": workdir.name})
    ckpts.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch_pair(root: pathlib.Path, out: pathlib.Path) -> list[subprocess.Popen]:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}  # one CPU device each
    env.update(
        JAX_PLATFORMS="cpu",
        PYTHONPATH=os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]),
        JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{_free_port()}",
        JAX_NUM_PROCESSES="2",
    )
    cmd = [sys.executable, "-c", WORKER, str(root), str(out)]
    return [
        subprocess.Popen(
            cmd,
            cwd=REPO,
            env=dict(env, JAX_PROCESS_ID=str(i)),
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        for i in range(2)
    ]


def _wait(procs: list[subprocess.Popen]) -> list[str]:
    try:
        logs = [p.communicate(timeout=TIMEOUT_S)[0] for p in procs]
    except subprocess.TimeoutExpired:
        for p in procs:
            p.kill()
        pytest.fail(f"the two processes did not finish within {TIMEOUT_S} s")
    for p, log in zip(procs, logs):
        assert p.returncode == 0 and log.strip().endswith("ok"), log[-3000:]
    return logs


def _restore(workdir: pathlib.Path, abstract):
    """Restores onto this process's one device, as `load_ed` does from a fresh state's arrays
    (the shardings tell orbax where to put a checkpoint saved across two processes)."""
    one = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=one), abstract)
    ckpts = loop.Checkpoints(workdir, keep=1)
    state, meta = ckpts.restore(target)
    ckpts.close()
    return state, meta


def _assert_close(a, b):
    assert len(a) == len(b) > 0
    for u, v in zip(a, b):
        np.testing.assert_allclose(np.asarray(u), np.asarray(v), rtol=2e-4, atol=2e-6)


@pytest.mark.slow
def test_two_processes_equal_one(tmp_path, tiny_root):
    procs = _launch_pair(tiny_root, tmp_path / "pair")
    run_pipelines(str(tiny_root), str(tmp_path / "one"))  # meanwhile, the same in this process
    _wait(procs)

    pair = json.loads((tmp_path / "pair" / "result.json").read_text())
    one = json.loads((tmp_path / "one" / "result.json").read_text())
    np.testing.assert_allclose(pair["ed"], one["ed"], rtol=1e-5)
    np.testing.assert_allclose(pair["gan"], one["gan"], rtol=1e-5)
    pair_params = list(np.load(tmp_path / "pair" / "params.npz").values())
    _assert_close(pair_params, list(np.load(tmp_path / "one" / "params.npz").values()))

    # The pair's checkpoints restore in this single process, onto its one device.
    ed_cfg, gan_cfg = C.preset("tiny")
    ed_target = jax.eval_shape(lambda: ed.create_train_state(ed_cfg, jax.random.key(1)))
    gan_target = jax.eval_shape(lambda: gan.create_gan_state(gan_cfg, 128, jax.random.key(1)))
    ed_state, meta = _restore(tmp_path / "pair" / "ed", ed_target)
    gan_state, _ = _restore(tmp_path / "pair" / "gan", gan_target)
    assert meta == {"kind": "ed"}
    assert (int(ed_state.step), int(gan_state.step)) == (ED_STEPS, GAN_STEPS)
    restored = jax.tree.leaves((ed_state.params, gan_state.g.params, gan_state.d.params))
    for u, v in zip(restored, pair_params):
        np.testing.assert_array_equal(np.asarray(u), v)


@pytest.mark.parametrize("owners", [[0], [0, 1], [1, 0], [0, 0, 1, 1], [0, 1, 0, 1], [2, 0, 1]])
def test_split_rows_covers_the_batch_once(owners):
    n = 12
    split = sharding.split_rows(n, owners)
    assert sorted(split) == sorted(set(owners))
    assert np.array_equal(np.sort(np.concatenate(list(split.values()))), np.arange(n))
    for p, rows in split.items():
        assert len(rows) == n * owners.count(p) // len(owners) and np.all(np.diff(rows) > 0)


def test_split_rows_refuses_an_uneven_batch():
    with pytest.raises(ValueError, match="batch size 13 is not divisible by the 2 devices"):
        sharding.split_rows(13, [0, 1])


@pytest.mark.parametrize("n_proc", [2, 3])
def test_loader_views_split_among_processes_without_overlap_or_loss(tiny_root, n_proc):
    """One epoch of the loader, each batch split among n_proc processes: every view is fed
    exactly once, by exactly one process."""
    train = load_packed(tiny_root, "train")
    fed = {p: [] for p in range(n_proc)}
    for b in batch_iterator(train, 6, 16, seed=0, epoch=0, drop_last=False, prefetch=0):
        for p, rows in sharding.split_rows(6, list(range(n_proc))).items():
            fed[p].append(b["index"][rows][b["valid"][rows]])
    views = np.concatenate([np.concatenate(v) for v in fed.values()])
    assert np.array_equal(np.sort(views), np.arange(len(train)))
