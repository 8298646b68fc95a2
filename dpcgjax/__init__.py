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

# first: on a single CPU it sizes XLA's thread pool before anything starts it (see hostcall)
from dpcgjax import hostcall  # noqa: F401
from dpcgjax.api import Completer, load
from dpcgjax.config import preset
from dpcgjax.io import read_points, write_points
from dpcgjax.losses import chamfer, emd
from dpcgjax.metrics import fscore

__all__ = ["Completer", "load", "preset", "read_points", "write_points", "emd", "chamfer", "fscore"]
