"""EMD solver options, one frozen dataclass per solver, their presets and epsilon schedules.

Epsilons are fractions of the pair's diameter (scale-free). `SinkhornOptions` drive the dense
or tiled Sinkhorn (the training loss, and the eval fallback under jit); `SparseOptions` the
multiscale kernel-truncated Sinkhorn; `CertifiedOptions` the auction with column generation.
The last two share the coarse Sinkhorn on subsamples and its candidate sets (`GuideOptions`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

MODES = ("eval", "train")
METHODS = ("auto", "sinkhorn", "sparse", "certified", "exact")
READOUTS = ("lower", "entropic", "debiased")
CANDIDATES = ("matched", "guide")
EXACT_MAX = 2048  # eval with method "auto": N up to which scipy's exact LSA is used


def _check_positive(opts, names) -> None:
    for name in names:
        if int(getattr(opts, name)) < 1:
            raise ValueError(f"{name} must be a positive integer, got {getattr(opts, name)!r}")


def _check_order(opts, pairs) -> None:
    for lo, hi in pairs:
        if not 0.0 < getattr(opts, lo) <= getattr(opts, hi):
            raise ValueError(
                f"need 0 < {lo} <= {hi}, got {lo}={getattr(opts, lo)}, {hi}={getattr(opts, hi)}"
            )


def _check_schedule(opts) -> None:
    if not 0.0 < opts.eps_factor < 1.0:
        raise ValueError(f"eps_factor must lie in (0, 1), got {opts.eps_factor}")
    if not 0.0 < opts.omega < 2.0:
        raise ValueError(f"omega must lie in (0, 2) for Sinkhorn to converge, got {opts.omega}")


@dataclass(frozen=True)
class Schedule:
    """The Sinkhorn schedule both Sinkhorns share (the dense one, the host solvers' coarse one).

    Attributes:
      eps_start, eps_factor: the schedule eps_k = eps_start * eps_factor**k (times the
        diameter) down to the solver's last epsilon.
      sweeps: sweeps (an f and a g update each) per epsilon level.
      omega: over-relaxation factor (1 = plain Sinkhorn; anything in (0, 2) converges).
      tile_rows, tile_cols: block shape of the tiled kernels (about 8 MB at 256 x 8192).
    """

    eps_start: float = 1.0
    eps_factor: float = 0.5
    sweeps: int = 10
    omega: float = 1.5
    tile_rows: int = 256
    tile_cols: int = 8192

    def __post_init__(self):
        _check_schedule(self)
        _check_positive(self, ("sweeps", "tile_rows", "tile_cols"))


@dataclass(frozen=True)
class SinkhornOptions(Schedule):
    """The dense or tiled log-domain Sinkhorn (`sinkhorn.sinkhorn_emd`).

    Attributes (besides `Schedule`'s):
      eps_end: the last epsilon (a fraction of the diameter); final_sweeps: sweeps at it.
      scale: the length the relative epsilons multiply; None: each pair's diameter. Either
        way a constant for the gradient (a loss that could lower its entropic bias by
        shrinking the cloud's extent would pull its extreme points inward).
      readout: "lower" (the certified c-transform bound), "entropic" (the differentiable
        entropic dual: the training loss) or "debiased" (the Sinkhorn divergence S(x, y) -
        S(x, x) / 2 - S(y, y) / 2, differentiable, 0 at x = y, at three solves' cost).
      tile_threshold: N above which the tiled kernels replace the dense N x N cost.
    """

    eps_end: float = 3e-3
    final_sweeps: int = 100
    scale: float | None = None
    readout: str = "lower"
    tile_threshold: int = 4096

    def __post_init__(self):
        super().__post_init__()
        if self.readout not in READOUTS:
            raise ValueError(f"readout must be one of {READOUTS}, got {self.readout!r}")
        _check_order(self, [("eps_end", "eps_start")])
        if self.scale is not None and not self.scale > 0:
            raise ValueError(
                f"scale must be > 0 (a length) or None (the diameter), got {self.scale}"
            )
        _check_positive(self, ("final_sweeps", "tile_threshold"))


@dataclass(frozen=True)
class GuideOptions(Schedule):
    """The coarse Sinkhorn on subsamples (`sparse.coarse_guide`) and the candidate sets on
    its predicted destinations (`sparse.candidate_sets`), shared by the host solvers.

    Attributes (besides `Schedule`'s, the coarse schedule down to coarse_eps):
      coarse: subsample size of the coarse solve; coarse_eps: its last epsilon.
      k_near, k_moved: each point's candidates are its k_near nearest points of the other
        cloud and the k_moved nearest to its predicted destination.
      k_cap: most candidates kept per point (hubs beyond it lose their costliest).
      progress: a tqdm bar over the pairs (None: when N is at least 8192).
    """

    coarse: int = 1024
    coarse_eps: float = 0.02
    k_near: int = 16
    k_moved: int = 32
    k_cap: int = 64
    progress: bool | None = None

    def __post_init__(self):
        super().__post_init__()
        _check_order(self, [("coarse_eps", "eps_start")])
        _check_positive(self, ("coarse", "k_near", "k_cap"))
        if self.k_moved < 0:
            raise ValueError(f"k_moved must be >= 0, got {self.k_moved}")


@dataclass(frozen=True)
class SparseOptions(GuideOptions):
    """The multiscale sparse Sinkhorn (`sparse.sparse_emd_pair`; its value is a certified
    lower bound, which can be loose).

    Attributes (besides `GuideOptions`'):
      refine_mid, refine_end, refine_sweeps, refine_final: the first sparse stage anneals
        coarse_eps -> refine_mid, candidates are rebuilt from its plan, the second anneals
        2 refine_mid -> refine_end, with refine_sweeps per level and refine_final at the end.
    """

    refine_mid: float = 2e-3
    refine_end: float = 1.25e-4
    refine_sweeps: int = 40
    refine_final: int = 200

    def __post_init__(self):
        super().__post_init__()
        _check_order(self, [("refine_end", "refine_mid"), ("refine_mid", "coarse_eps")])
        _check_positive(self, ("refine_sweeps", "refine_final"))


@dataclass(frozen=True)
class CertifiedOptions(GuideOptions):
    """The certified solver (`certified.certified_pair`): an auction on candidate edges with
    column generation, bracketed by a feasible dual and a permutation.

    Attributes (besides `GuideOptions`'):
      candidates: the first candidate edges: "matched" (`candidates.matched_candidates`:
        each point's k_near nearest points and the k_match nearest to the partners, in an
        exact matching of `coarse` subsampled points, of its match_points nearest subsampled
        points) or "guide" (`sparse.candidate_sets` on the coarse Sinkhorn's destinations).
      match_points, k_match: see candidates.
      auction_eps_start, auction_eps_end: the auction's first and smallest bid increments,
        fractions of the diameter; eps falls by 4 per phase and stops once it is at most
        gap / 2 times the assignment's mean cost.
      auction_iters: most bidding rounds per phase; auction_width: most rows bidding in one
        round; auction_split: rows with more candidate edges than this bid from a second
        table (width / 8 of them a round), so that the hubs do not set every round's work.
      auction_final_iters: most rounds of the last phase (up to 64 rows bid from a queue)
        before the rows still unassigned go to the repair.
      auction_tail: a phase ends once at most this fraction of the rows is unassigned.
      k_grow: a row whose best column over all pairs is no candidate gets it and its k_grow
        nearest columns as edges.
      path_repair: complete the assignment by successive shortest paths on the candidate
        graph (`repair.shortest_path_completion`) and go on from the prices it leaves;
        False: exactly on a neighbourhood of the rows left unassigned (scipy LSA), with
        chain_repair the rows on the cheapest alternating paths to the free columns too.
      second_pass: the columns' side of the dual (a second full pass) is computed once the
        one-sided bracket is at most second_pass * gap (and in the last round).
      rounds: most rounds of column generation (full N^2 passes).
      gap: the relative bracket (upper - lower) / upper at which to stop; a bracket still
        wider after `rounds` is a RuntimeWarning.
      merged_max: clouds that repeat points are solved exactly through their merged points
        (`merged`) when those have at most this many pairs (0: never).
    """

    candidates: str = "matched"
    match_points: int = 3
    k_match: int = 16
    auction_eps_start: float = 0.05
    auction_eps_end: float = 1e-6
    auction_iters: int = 5000
    auction_width: int = 512
    auction_split: int = 128
    auction_final_iters: int = 1000
    auction_tail: float = 0.004
    k_grow: int = 32
    chain_repair: bool = True
    path_repair: bool = True
    second_pass: float = 8.0
    rounds: int = 16
    gap: float = 0.01
    merged_max: int = 1 << 22

    def __post_init__(self):
        super().__post_init__()
        if self.candidates not in CANDIDATES:
            raise ValueError(f"candidates must be one of {CANDIDATES}, got {self.candidates!r}")
        _check_positive(self, ("match_points", "k_match", "auction_split", "rounds"))
        if self.k_grow < 0 or self.merged_max < 0:
            raise ValueError(
                f"k_grow and merged_max must be >= 0, got {self.k_grow}, {self.merged_max}"
            )


OPTIONS = {"sinkhorn": SinkhornOptions, "sparse": SparseOptions, "certified": CertifiedOptions}
# The metric's Sinkhorn is accurate; the loss's a short schedule that stops near the point
# spacing of a 1024-point cloud, cheap enough for batch 32 every training step.
TRAIN = SinkhornOptions(eps_start=0.25, eps_end=0.01, sweeps=2, final_sweeps=6, readout="entropic")
PRESETS = {"eval": SinkhornOptions(), "train": TRAIN}


def option_names(method: str) -> set[str]:
    """The option names of a method ("exact": none)."""
    cls = OPTIONS.get(method)
    return {f.name for f in dataclasses.fields(cls)} if cls else set()


def options_for(method: str = "certified", mode: str = "eval", **overrides):
    """The options of `method` ("sinkhorn", "sparse" or "certified") with field overrides,
    from the preset of `mode` ("eval" or "train"; only the Sinkhorn's differ), e.g.
    `options_for("certified", gap=0.005)`."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if method not in OPTIONS:
        raise ValueError(f"options are per method, one of {sorted(OPTIONS)}, got {method!r}")
    unknown = sorted(set(overrides) - option_names(method))
    if unknown:
        raise ValueError(
            f"unknown EMD option(s) {unknown} for method {method!r}; its options are "
            f"{sorted(option_names(method))}"
        )
    base = PRESETS[mode] if method == "sinkhorn" else OPTIONS[method]()
    return dataclasses.replace(base, **overrides)


def eps_schedule(opts: SinkhornOptions) -> np.ndarray:
    """Relative epsilons, one per sweep: `sweeps` per level of the geometric decay, then
    `final_sweeps` at eps_end. -> [T] float32 (times the diameter at run time)."""
    return geometric_schedule(
        opts.eps_start, opts.eps_end, opts.eps_factor, opts.sweeps, opts.final_sweeps
    )


def geometric_schedule(start: float, end: float, factor: float, sweeps: int, final: int):
    """`sweeps` epsilons per level of start * factor**k down to end, then `final` at end
    -> [T] float32."""
    levels = max(0, math.ceil(math.log(end / start) / math.log(factor)))
    decay = [max(end, start * factor**k) for k in range(levels)]
    return np.asarray(np.repeat(decay, sweeps).tolist() + [end] * final, np.float32)
