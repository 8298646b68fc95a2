"""Host callbacks run with the default floating-point environment (see dpcgjax/hostcall.py)."""

import subprocess
import sys
import textwrap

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
