"""dpcgjax: DPCG-Net dense point cloud completion in JAX/Flax.

The notebook API:

    import dpcgjax
    completer = dpcgjax.load()                       # shipped weights (cpu-fast), ED + G
    dense = completer.complete(points)               # [N, 3] -> [16384, 3], in the input's frame
    dpcgjax.emd(x, y); dpcgjax.chamfer(x, y, variant="l1"); dpcgjax.fscore(x, y)
    dpcgjax.read_points("scan.pcd"); dpcgjax.write_points("out.ply", dense)

Training: `dpcgjax.train.ed.train_and_evaluate(cfg, workdir)` and
`dpcgjax.train.gan.train_and_evaluate(cfg, workdir, ed_workdir)`, with configs from
`dpcgjax.config.preset("paper" | "cpu" | "cpu-long" | "cpu-fast" | "tables" | "tiny")`.
"""

__version__ = "0.1.0"

# first: on a single CPU it sizes XLA's thread pool before anything starts jax (see threads)
from dpcgjax import threads  # noqa: F401

# The API loads on first use, so that `python -m dpcgjax --help` and the data builder start
# without importing jax.
_EXPORTS = {
    "Completer": "dpcgjax.api",
    "load": "dpcgjax.api",
    "preset": "dpcgjax.config",
    "read_points": "dpcgjax.io",
    "write_points": "dpcgjax.io",
    "chamfer": "dpcgjax.losses",
    "emd": "dpcgjax.losses",
    "fscore": "dpcgjax.metrics",
}
__all__ = list(_EXPORTS)


def __getattr__(name: str):
    import importlib

    if name not in _EXPORTS:  # a submodule, as `import dpcgjax` once loaded some: dpcgjax.api
        try:
            return importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"{__name__}.{name}":
                raise  # the submodule exists and lacks a dependency
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
