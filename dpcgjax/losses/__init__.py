"""Set distances between point clouds: Sinkhorn EMD (paper eq. 7) and kNN chamfer (eq. 8)."""

from dpcgjax.losses.chamfer import chamfer
from dpcgjax.losses.emd import emd

__all__ = ["chamfer", "emd"]
