"""Earth mover's distance (paper eq. 7), exact or certified, and its Sinkhorn training loss.

    EMD(P1, P2) = min_{phi: P1 -> P2 bijective} 1/|P1| sum_x ||x - phi(x)||_2        (eq. 7)

The cost is the Euclidean distance, not its square. With uniform weights 1/N on both clouds
the optimal transport plan of this cost is a permutation (Birkhoff), so the OT value is eq. 7.

Modules, geometry apart from solvers:

* `options`: one frozen options class per solver (`SinkhornOptions`, `SparseOptions`,
  `CertifiedOptions`), their presets and epsilon schedules.
* `kernels`: distances, and the dense or tiled (online, block by block) reductions over the
  cost: softmin, hardmin (the c-transform), plan gradient and plan cost.
* `sinkhorn`: log-domain Sinkhorn with epsilon scaling and over-relaxation; the entropic
  value with its envelope-theorem gradient (the training loss); the batched Sinkhorn EMD.
* `bounds`: certified readouts of any potentials (the c-transform lower bound, the
  rounded-plan upper bound) and the certified `Bracket` of one pair.
* `exact`: scipy's linear_sum_assignment through a host callback.
* `sparse`: the multiscale, kernel-truncated Sinkhorn (candidate sets on the host).
* `certified` (the driver), `candidates`, `auction` (device kernels), `repair` (host): the
  eval solver above the exact size, an auction on candidate edges with column generation
  over all N^2 reduced costs, bracketed by a dual and a permutation.
* `merged`: clouds that repeat points, solved exactly through their distinct points.
* `api`: `emd(x, y, mode=..., method=..., return_bounds=...)` and its result `EMDResult`.
"""

from dpcgjax.losses.emd.api import EMDResult, emd, validate_pair
from dpcgjax.losses.emd.bounds import Bracket, c_transform_bound, rounded_plan_bound
from dpcgjax.losses.emd.exact import exact_emd
from dpcgjax.losses.emd.kernels import blockwise, diameter, hardmin, pairwise_dist, softmin
from dpcgjax.losses.emd.options import (
    EXACT_MAX,
    METHODS,
    MODES,
    PRESETS,
    READOUTS,
    TRAIN,
    CertifiedOptions,
    GuideOptions,
    SinkhornOptions,
    SparseOptions,
    eps_schedule,
    options_for,
)
from dpcgjax.losses.emd.sinkhorn import (
    Potentials,
    entropic_value,
    sinkhorn_emd,
    sinkhorn_potentials,
)
from dpcgjax.losses.emd.sparse import candidate_sets, coarse_guide, sparse_emd_pair

__all__ = [
    "Bracket",
    "CertifiedOptions",
    "EMDResult",
    "EXACT_MAX",
    "GuideOptions",
    "METHODS",
    "MODES",
    "PRESETS",
    "READOUTS",
    "SinkhornOptions",
    "SparseOptions",
    "TRAIN",
    "Potentials",
    "blockwise",
    "c_transform_bound",
    "candidate_sets",
    "coarse_guide",
    "diameter",
    "emd",
    "entropic_value",
    "eps_schedule",
    "exact_emd",
    "hardmin",
    "options_for",
    "pairwise_dist",
    "rounded_plan_bound",
    "sinkhorn_emd",
    "sinkhorn_potentials",
    "softmin",
    "sparse_emd_pair",
    "validate_pair",
]
