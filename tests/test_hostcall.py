"""Host callbacks run with the default floating-point environment (see dpcgjax/hostcall.py)."""

import os
import subprocess
import sys
import textwrap

import pytest

# Under XLA's flush-to-zero state, cKDTree's build on this synthetic airplane recursed until
# the stack overflowed (a segfault), so the check runs in a child process.
SCRIPT = textwrap.dedent(
    """
    import jax, jax.numpy as jnp, numpy as np
    from dpcgjax.data.synthetic import make_model
    from dpcgjax.losses import chamfer
    _, y = make_model("airplane", [0, 0, 136])
    y = jnp.asarray(y)[None]
    d = jax.jit(lambda a, b: chamfer(a, b))(0.9 * y, y)
    assert np.isfinite(np.asarray(d)).all()
    print("ok")
    """
)


def test_kdtree_callback_survives_xla_fpu_state():
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), (
        out.returncode,
        out.stderr[-2000:],
    )


def test_default_fpu_restores_the_callers_state():
    import ctypes

    from dpcgjax import hostcall

    if hostcall._LIBM is None:
        return
    before = ctypes.create_string_buffer(256)
    after = ctypes.create_string_buffer(256)
    hostcall._LIBM.fegetenv(before)
    with hostcall.default_fpu():
        pass
    hostcall._LIBM.fegetenv(after)
    assert before.raw[:32] == after.raw[:32]


# Pinned to one CPU without NPROC, this hung on its fifth batch: JAX's copy of the callback's
# arguments waited for the one pool thread, which waited for the callback.
ONE_CPU = textwrap.dedent(
    """
    import os
    os.environ.pop("NPROC", None)
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    import numpy as np
    from dpcgjax import metrics
    assert os.environ["NPROC"] == "2"
    rng = np.random.default_rng(0)
    for _ in range(8):
        x, y = (rng.normal(size=(8, 16384, 3)).astype(np.float32) for _ in range(2))
        assert np.isfinite(np.asarray(metrics.cd_paper_x1e3(x, y))).all()
    print("ok")
    """
)


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs CPU affinity (Linux)")
def test_callbacks_finish_on_a_single_cpu():
    env = {k: v for k, v in os.environ.items() if k != "NPROC"}
    out = subprocess.run(
        [sys.executable, "-c", ONE_CPU], capture_output=True, text=True, timeout=240, env=env
    )
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-2000:]


def test_spare_thread_only_where_one_cpu_and_no_nproc(monkeypatch):
    from dpcgjax import threads

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0}, raising=False)
    env = {}
    assert threads.spare_thread(env) and env == {"NPROC": "2"}
    assert not threads.spare_thread({"NPROC": "1"})  # the user's own setting stands
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    assert not threads.spare_thread({})
