"""XLA's CPU thread pool, sized before jax starts (standard library only).

With one CPU, a host callback's argument copy can wait for the very thread that waits for the
callback (`hostcall`), so the pool needs a spare thread. XLA reads NPROC when its CPU client
starts; `import dpcgjax` runs this module first, before anything imports jax.
"""

from __future__ import annotations

import os


def spare_thread(environ=os.environ) -> bool:
    """Sets NPROC=2 for XLA's CPU pool where the process may use a single CPU and NPROC is
    unset (see the module) -> whether it did."""
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    cpus = len(affinity) if affinity is not None else (os.cpu_count() or 1)
    if cpus >= 2 or "NPROC" in environ:
        return False
    environ["NPROC"] = "2"
    return True


spare_thread()
