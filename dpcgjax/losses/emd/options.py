"""EMD solver options: the frozen `EMDOptions`, the eval and train presets, epsilon schedules."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

MODES = ("eval", "train")
METHODS = ("auto", "sinkhorn", "sparse", "certified", "exact")
READOUTS = ("lower", "entropic", "debiased")
CANDIDATES = ("matched", "guide")


# ----------------------------------------------------------------------------- options


@dataclass(frozen=True)
class EMDOptions:
    """Knobs of the EMD solver. Epsilons are fractions of the pair's diameter (scale-free).

    Attributes:
      method: "auto" (eval: exact up to `exact_max` points, certified above; train:
        sinkhorn), "sinkhorn" (dense or tiled JAX Sinkhorn), "sparse" (multiscale kNN
        Sinkhorn, eval only: its value is a certified lower bound, which can be loose),
        "certified" (auction + column generation: a bracket within `gap`, eval only) or
        "exact" (scipy's LSA on the host, eval only).
      eps_start, eps_end, eps_factor: the Sinkhorn schedule eps_k = max(eps_end,
        eps_start * eps_factor**k), times the diameter.
      sweeps: Sinkhorn sweeps (an f and a g update each) per epsilon level.
      final_sweeps: extra sweeps at eps_end.
      omega: over-relaxation factor (1 = plain Sinkhorn; anything in (0, 2) converges).
      scale: the length the relative epsilons multiply; None: each pair's diameter. Either
        way it is a constant for the gradient (a loss that could lower its entropic bias by
        shrinking the cloud's extent would pull its extreme points inward).
      readout: value of the sinkhorn method: "lower" (the certified c-transform bound),
        "entropic" (the differentiable entropic dual: the training loss) or "debiased" (the
        Sinkhorn divergence S(x, y) - S(x, x) / 2 - S(y, y) / 2, differentiable; it is 0 at
        x = y, where the entropic value is not, at three Sinkhorn solves' cost).
      tile_rows, tile_cols: block shape of the tiled kernels (about 8 MB at 256 x 8192).
      tile_threshold: N above which the tiled kernels replace the dense N x N cost.
      exact_max: eval with method "auto": N up to which scipy's exact LSA is used.
      k_near, k_moved: sparse: each point's candidates are its k_near nearest points of the
        other cloud and the k_moved nearest to its predicted destination.
      k_cap: sparse: most candidates kept per point (hubs beyond it lose their costliest).
      coarse, coarse_eps: sparse: subsample size and final epsilon of the coarse solve.
      refine_mid, refine_end, refine_sweeps, refine_final: sparse: the first sparse stage
        anneals coarse_eps -> refine_mid, candidates are rebuilt from its plan, the second
        anneals 2 refine_mid -> refine_end, with refine_sweeps per level (the sparse sweep is
        cheap, so many) and refine_final at the end.
      candidates: certified: the first candidate edges: "matched" (`matched_candidates`:
        each point's k_near nearest points and the k_match nearest to the partners, in an
        exact LSA matching of `coarse` subsampled points, of its match_points nearest
        subsampled points) or "guide" (`candidate_sets` on the coarse Sinkhorn's
        destinations, as the sparse method).
      match_points, k_match: certified, "matched": see candidates.
      auction_eps_start, auction_eps_end: certified: the auction's first and smallest bid
        increments, fractions of the pair's diameter; eps decreases by 4 per phase and stops
        once it is at most gap / 2 times the assignment's mean cost.
      auction_iters: certified: most bidding rounds per phase.
      auction_width: certified: most rows bidding in one auction round.
      auction_split: certified: rows with more candidate edges than this bid from a second
        table (width / 8 of them a round), so that the hubs do not set every round's work.
      auction_final_iters: certified: most rounds of the last phase (up to 64 rows bid from a
        queue, `auction_queue`) before the rows still unassigned go to the exact repair.
      auction_tail: certified: a phase ends once at most this fraction of the rows is
        unassigned; the last phase's leftover rows are matched exactly (scipy LSA).
      k_grow: certified: a row whose best column over all pairs is no candidate gets it and
        its k_grow nearest columns as edges.
      tight_columns: certified: with column generation, also add each column's tight row
        under the double c-transform (f, g) as an edge.
      reprice: certified: after each full pass, the auction goes on from the prices -g of the
        double c-transform instead of its own.
      chain_repair: certified: the exact repair of the rows left unassigned also re-solves
        the rows on the cheapest alternating paths from them to the free columns.
      path_repair: certified: complete the assignment by successive shortest paths on the
        candidate graph (the Hungarian method's augmentations, `shortest_path_completion`)
        instead of the exact repair of a neighbourhood, and go on from the prices it leaves.
      second_pass: certified: the columns' side of the dual (a second full pass) is computed
        once the one-sided bracket is at most second_pass * gap (and in the last round).
      rounds: certified: most rounds of column generation (full N^2 passes).
      gap: certified: the relative bracket (upper - lower) / upper at which to stop.
      progress: a tqdm bar over the pairs of the sparse and exact methods (None: when N is
        at least 8192).
    """

    method: str = "auto"
    eps_start: float = 1.0
    eps_end: float = 3e-3
    eps_factor: float = 0.5
    sweeps: int = 10
    final_sweeps: int = 100
    omega: float = 1.5
    scale: float | None = None
    readout: str = "lower"
    tile_rows: int = 256
    tile_cols: int = 8192
    tile_threshold: int = 4096
    exact_max: int = 2048
    k_near: int = 16
    k_moved: int = 32
    k_cap: int = 64
    coarse: int = 1024
    coarse_eps: float = 0.02
    refine_mid: float = 2e-3
    refine_end: float = 1.25e-4
    refine_sweeps: int = 40
    refine_final: int = 200
    progress: bool | None = None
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
    tight_columns: bool = False
    reprice: bool = False
    chain_repair: bool = True
    path_repair: bool = True
    second_pass: float = 8.0
    rounds: int = 16
    gap: float = 0.01

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.candidates not in CANDIDATES:
            raise ValueError(f"candidates must be one of {CANDIDATES}, got {self.candidates!r}")
        if self.readout not in READOUTS:
            raise ValueError(f"readout must be one of {READOUTS}, got {self.readout!r}")
        for lo, hi in (
            ("eps_end", "eps_start"),
            ("refine_end", "refine_mid"),
            ("refine_mid", "coarse_eps"),
        ):
            if not 0.0 < getattr(self, lo) <= getattr(self, hi):
                raise ValueError(
                    f"need 0 < {lo} <= {hi}, got {lo}={getattr(self, lo)}, {hi}={getattr(self, hi)}"
                )
        if not 0.0 < self.eps_factor < 1.0:
            raise ValueError(f"eps_factor must lie in (0, 1), got {self.eps_factor}")
        if self.scale is not None and not self.scale > 0:
            raise ValueError(
                f"scale must be > 0 (a length) or None (the diameter), got {self.scale}"
            )
        if not 0.0 < self.omega < 2.0:
            raise ValueError(f"omega must lie in (0, 2) for Sinkhorn to converge, got {self.omega}")
        positive = (
            "sweeps",
            "final_sweeps",
            "tile_rows",
            "tile_cols",
            "tile_threshold",
            "k_near",
            "coarse",
        )
        positive += ("refine_sweeps", "refine_final", "k_cap", "match_points", "k_match")
        positive += ("auction_split",)
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        if self.exact_max < 0 or self.k_moved < 0 or self.k_grow < 0:
            raise ValueError(
                f"exact_max, k_moved and k_grow must be >= 0, got {self.exact_max}, "
                f"{self.k_moved}, {self.k_grow}"
            )


# The metric: accurate. The loss: a short schedule that stops near the point spacing of a
# 1024-point cloud, cheap enough for batch 32 every training step.
EVAL = EMDOptions()
TRAIN = EMDOptions(
    method="sinkhorn", eps_start=0.25, eps_end=0.01, sweeps=2, final_sweeps=6, readout="entropic"
)
PRESETS = {"eval": EVAL, "train": TRAIN}


def options_for(mode: str = "eval", **overrides) -> EMDOptions:
    """The preset of `mode` ("eval" or "train") with field overrides, e.g. `eps_end=1e-3`."""
    if mode not in PRESETS:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    fields = {f.name for f in dataclasses.fields(EMDOptions)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown EMD option(s) {unknown}; valid options are {sorted(fields)}")
    return dataclasses.replace(PRESETS[mode], **overrides)


def eps_schedule(opts: EMDOptions) -> np.ndarray:
    """Relative epsilons, one per sweep: `sweeps` per level of the geometric decay, then
    `final_sweeps` at eps_end. -> [T] float32 (times the diameter at run time)."""
    return _schedule(opts.eps_start, opts.eps_end, opts.eps_factor, opts.sweeps, opts.final_sweeps)


def _schedule(start: float, end: float, factor: float, sweeps: int, final: int) -> np.ndarray:
    levels = max(0, math.ceil(math.log(end / start) / math.log(factor)))
    decay = [max(end, start * factor**k) for k in range(levels)]
    return np.asarray(np.repeat(decay, sweeps).tolist() + [end] * final, np.float32)
