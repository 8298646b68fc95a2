"""Host repair of the auction's partial assignment into a permutation: successive shortest
paths on the candidate graph (`shortest_path_completion`, the default) or an exact LSA on a
neighbourhood of the unassigned rows (`complete_permutation`, with `chain_rows`)."""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial.distance import cdist


def owners(person: np.ndarray) -> np.ndarray:
    """The row holding each column of a partial assignment person [N] (-1: none) -> [N]."""
    owner = np.full(len(person), -1)
    owner[person[person >= 0]] = np.flatnonzero(person >= 0)
    return owner


def complete_permutation(
    x: np.ndarray,
    y: np.ndarray,
    person: np.ndarray,
    graph: tuple[np.ndarray, np.ndarray] | None = None,
    hops: int = 2,
    fan: int = 6,
    limit: int = 3000,
    chains: np.ndarray | None = None,
) -> np.ndarray:
    """The auction's partial assignment person [N] (-1: unassigned) completed to a
    permutation, exactly on a neighbourhood of the unassigned rows (scipy LSA).

    With the candidate graph (idx [N, K], cost [N, K]), the rows re-solved are the unassigned
    ones, the rows `chains` [R] (e.g. `chain_rows`) and, `hops` times over, the owners of
    their `fan` cheapest candidate columns (while at most `limit` rows); they are matched
    exactly to the columns they held and the free ones. Without the graph only the
    unassigned rows (and `chains`) are.
    """
    perm = person.copy()
    rows = np.flatnonzero(perm < 0)
    if not rows.size:
        return perm
    if chains is not None:
        rows = np.union1d(rows, chains)
    owner = owners(perm)
    for _ in range(hops if graph is not None else 0):
        idx, cost = graph
        near = np.take_along_axis(idx[rows], np.argsort(cost[rows], axis=1)[:, :fan], axis=1)
        grown = np.union1d(rows, owner[near.ravel()][owner[near.ravel()] >= 0])
        if len(grown) > limit:
            break
        rows = grown
    cols = np.concatenate([perm[rows][perm[rows] >= 0], np.flatnonzero(owner < 0)])
    _, c = linear_sum_assignment(cdist(x[rows], y[cols]))
    perm[rows] = cols[c]
    return perm


def chain_rows(idx, cost, price, person, limit: int = 3000) -> np.ndarray:
    """Rows on the cheapest alternating paths from the unassigned rows to the free columns.

    The residual graph has an arc from row i to each candidate column k, weighted by its
    reduced cost C_ik + p_k - min_k' (C_ik' + p_k') >= 0, and an arc from each held column
    to its row (weight 0); one Dijkstra from all unassigned rows at once reaches the free
    columns. A free column far from every unassigned row is reached through a chain of
    displacements, which a neighbourhood of the unassigned rows misses.

    Args:
      idx, cost: [N, K] the candidate graph (inf cost on padding); price: [N];
      person: [N] int the column of each row, -1 if unassigned.
      limit: most rows returned (the paths of the nearest free columns first).
    Returns:
      rows [R] int64, sorted, the unassigned rows among them.
    """
    n = len(person)
    start = np.flatnonzero(person < 0)
    owner = owners(person)
    fin = np.isfinite(cost)
    z = np.where(fin, cost + price[idx], np.inf)
    red = (z - z.min(axis=1, keepdims=True))[fin]
    held = np.flatnonzero(owner >= 0)
    src = np.concatenate([np.nonzero(fin)[0], n + held])
    dst = np.concatenate([n + idx[fin], owner[held]])
    # A small floor keeps zero-weight arcs as arcs in the sparse matrix.
    weight = np.concatenate([red, np.zeros(len(held))]) + 1e-12
    graph = csr_matrix((weight, (src, dst)), shape=(2 * n, 2 * n))
    dist, pred, _ = dijkstra(graph, indices=start, min_only=True, return_predecessors=True)
    free = n + np.flatnonzero(owner < 0)
    free = free[np.isfinite(dist[free])]
    keep = set(start.tolist())
    for node in free[np.argsort(dist[free], kind="stable")]:
        while node >= 0 and not (node < n and node in keep):
            if node < n:
                keep.add(int(node))
            node = pred[node]
        if len(keep) >= limit:
            break
    return np.asarray(sorted(keep), np.int64)


def _trace_path(pred: np.ndarray, end: int) -> list[int]:
    """The nodes of Dijkstra's tree path that ends at `end`, from its source."""
    path = [end]
    while pred[path[-1]] >= 0:
        path.append(int(pred[path[-1]]))
    return path[::-1]


def _edge_list(idx: np.ndarray, cost: np.ndarray):
    """The padded graph idx, cost [N, K] as flat edges in row order -> (indptr [N + 1],
    rows [E], cols [E] int64, costs [E] float64)."""
    fin = np.isfinite(cost)
    indptr = np.concatenate([[0], np.cumsum(fin.sum(axis=1))])
    rows = np.repeat(np.arange(len(idx)), np.diff(indptr))
    return indptr, rows, idx[fin].astype(np.int64), cost[fin].astype(np.float64)


def _residual_graph(indptr, cols, reduced, owner) -> csr_matrix:
    """The assignment's residual graph on 2N nodes (rows, then N + columns): row i -> each
    of its columns, weighted by the edge's reduced cost (values down to -eps, the auction's
    slack, read as 0), and column j -> its owner row (weight 0). A row's arc to its own column
    only closes a zero cycle, so it stays. Rows come in order, so the CSR arrays are written
    directly; a small floor keeps zero weights as arcs."""
    n = len(owner)
    held = owner >= 0
    ptr = np.concatenate([indptr, indptr[-1] + np.cumsum(held)])
    indices = np.concatenate([n + cols, owner[held]])
    data = np.concatenate([np.maximum(reduced, 0.0), np.zeros(int(held.sum()))]) + 1e-12
    return csr_matrix((data, indices, ptr), shape=(2 * n, 2 * n))


def shortest_path_completion(
    idx: np.ndarray, cost: np.ndarray, price: np.ndarray, person: np.ndarray, tol: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Completes a partial assignment on the candidate graph by successive shortest paths.

    The Hungarian method's augmentations: one Dijkstra on reduced costs from all unassigned
    rows at once, then augmentation along vertex-disjoint shortest paths to free columns,
    then the column prices lowered by the distances (capped at the longest path taken), so
    that every reduced cost stays >= 0 and the new matched edges are tight. Started from an
    eps-complementary-slack auction state, reduced costs down to -eps are read as 0, so the
    result is optimal on the graph up to that slack; a row further than `tol` from its best
    candidate starts unassigned (the method needs its matched edges tight).

    Args:
      idx, cost: [N, K] the candidate graph (inf cost on padding); it must hold a perfect
        matching (the rank matchings guarantee one).
      price: [N] column prices (rows minimise C_ik + p_k).
      person: [N] int, the column of each row, -1 if unassigned.
      tol: the largest slack C_i,person(i) + p_person(i) - min_k (C_ik + p_k) kept (up to
        float32 rounding of the values).
    Returns:
      (perm [N] int64, a permutation; price [N] float64, the prices it is tight under).
    """
    n = len(person)
    perm, p = np.asarray(person, np.int64).copy(), np.asarray(price, np.float64).copy()
    # Flat edges: each round's work is one pass over the E edges, not several over N x K.
    indptr, rows, cols, c = _edge_list(np.asarray(idx), np.asarray(cost))
    z = c + p[cols]
    own = np.full(n, -1)  # the edge of each row's own column
    hit = np.flatnonzero(cols == perm[rows])
    own[rows[hit]] = hit
    slack = np.where(own >= 0, z[own], np.inf) - np.minimum.reduceat(z, indptr[:-1])
    # The auction bids in float32: a row whose last bid left it exactly eps-slack reads up
    # to a few float32 ulps of its values above eps (about 2,500 rows of 16,384 at eps 1e-4).
    # Freeing them only re-solved rows that were already eps-optimal.
    rounding = 8 * np.finfo(np.float32).eps * float(np.max(np.abs(z)))
    free = slack > tol + rounding  # also a column that is not among the row's edges
    perm[free], own[free] = -1, -1
    limit = None
    while (perm < 0).any():
        z = c + p[cols]
        start = np.flatnonzero(perm < 0)
        u = np.where(perm >= 0, z[own], np.minimum.reduceat(z, indptr[:-1]))
        owner = owners(perm)
        reduced = z - u[rows]
        graph = _residual_graph(indptr, cols, reduced, owner)
        if limit is None:  # a first search radius: a few typical steps from the free rows
            step = np.maximum(reduced[np.isin(rows, start)], 0.0)
            limit = 4.0 * float(np.mean(step)) + 1e-9
        # Dijkstra stops at `limit`: only the region near the free rows is searched, and the
        # radius grows until a free column is reached.
        while True:
            dist, pred, _ = dijkstra(
                graph, indices=start, min_only=True, return_predecessors=True, limit=limit
            )
            ends = n + np.flatnonzero(owner < 0)
            ends = ends[np.isfinite(dist[ends])]
            if ends.size:
                break
            if np.isinf(limit):
                raise ValueError("the candidate graph holds no perfect matching")
            limit = 4.0 * limit if limit < 1e6 else np.inf
        used = np.zeros(2 * n, bool)
        reach = 0.0
        for end in ends[np.argsort(dist[ends], kind="stable")]:
            path = _trace_path(pred, int(end))
            if used[path].any():
                continue
            used[path] = True
            reach = dist[end]
            for r, col in zip(path[0::2], path[1::2]):
                perm[r] = col - n
                e = indptr[r] + np.flatnonzero(cols[indptr[r] : indptr[r + 1]] == col - n)
                own[r] = e[np.argmin(c[e])]
        p -= np.minimum(dist[n:], reach)
    return perm, p
