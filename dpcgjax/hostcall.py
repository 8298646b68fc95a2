"""Host callbacks that run with the default floating-point environment.

XLA's CPU runtime executes with flush-to-zero / denormals-are-zero set, and a host callback
inherits that state. scipy's cKDTree build can then recurse without end on ordinary clouds
(seen here on a synthetic airplane: a segfault from a 34,000-frame stack). Every host callback
of the package goes through `pure_callback` below, which restores glibc's default environment
(`fesetenv(FE_DFL_ENV)`) for the duration of the call and puts XLA's back afterwards.

JAX copies a callback's arguments onto the CPU device with XLA's thread pool, which has as
many threads as the process may use CPUs. With one CPU (`taskset -c 0`, a one-core container)
that copy can wait for the very thread that waits for the callback, and chamfer's kd-tree or
the exact EMD hangs for good (seen on the fifth batch of 8 x 16384 points). XLA sizes the pool
from NPROC when its CPU client starts, so importing dpcgjax sets NPROC=2 there
(`threads.spare_thread`), which is before any computation as long as dpcgjax is imported first.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
from collections.abc import Callable
from typing import Any

import jax

_FE_DFL_ENV = ctypes.c_void_p(-1)  # glibc's FE_DFL_ENV is ((const fenv_t *) -1)


def _load_libm():
    name = ctypes.util.find_library("m")
    try:
        lib = ctypes.CDLL(name or "libm.so.6")
        lib.fegetenv, lib.fesetenv  # noqa: B018  (both must exist)
        return lib
    except (OSError, AttributeError):
        return None


_LIBM = _load_libm()


@contextlib.contextmanager
def default_fpu():
    """Runs the block with the C library's default floating-point environment."""
    if _LIBM is None:
        yield
        return
    saved = ctypes.create_string_buffer(256)  # larger than fenv_t on every glibc target
    _LIBM.fegetenv(saved)
    _LIBM.fesetenv(_FE_DFL_ENV)
    try:
        yield
    finally:
        _LIBM.fesetenv(saved)


def pure_callback(fn: Callable, result_shape_dtypes: Any, *args, **kwargs):
    """`jax.pure_callback` whose host function runs under `default_fpu`."""

    @functools.wraps(fn)
    def wrapped(*a):
        with default_fpu():
            return fn(*a)

    return jax.pure_callback(wrapped, result_shape_dtypes, *args, **kwargs)
