"""The data layer's imports: `dpcgjax.points` is numpy-only, and no import cycle runs through
`dpcgjax.io`, `dpcgjax.points` or `dpcgjax.data` (once io -> data.pipeline -> data.pcn -> io)."""

import ast
import pathlib

import numpy as np

from dpcgjax import points
from dpcgjax.data import pipeline

PACKAGE = pathlib.Path(__file__).resolve().parents[2] / "dpcgjax"


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _import_graph() -> dict[str, set[str]]:
    """Module -> the dpcgjax modules it imports anywhere in its body (lazy imports included)."""
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found.add(node.module)
                found |= {f"{node.module}.{a.name}" for a in node.names}
        graph[name] = {m for m in found if m in modules and m != name}
    return graph


def _cycle_through(graph: dict[str, set[str]], start: str) -> list[str] | None:
    """A path start -> ... -> start if one exists (depth-first search)."""
    stack, seen = [(start, [start])], set()
    while stack:
        node, path = stack.pop()
        for nxt in graph[node]:
            if nxt == start:
                return path + [start]
            if nxt not in seen:
                seen.add(nxt)
                stack.append((nxt, path + [nxt]))
    return None


def test_no_import_cycle_through_the_data_layer():
    graph = _import_graph()
    layer = [
        m for m in graph if m in ("dpcgjax.io", "dpcgjax.points") or m.startswith("dpcgjax.data")
    ]
    assert "dpcgjax.data.pipeline" in layer and "dpcgjax.data.kitti" in layer
    cycles = {m: c for m in layer if (c := _cycle_through(graph, m))}
    assert not cycles, cycles


def test_points_imports_only_numpy():
    tree = ast.parse((PACKAGE / "points.py").read_text())
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert imported == {"__future__", "numpy"}


def test_pipeline_serves_the_same_functions():
    assert pipeline.resample is points.resample and pipeline.pad_with_mask is points.pad_with_mask
    pts = np.arange(30, dtype=np.float32).reshape(10, 3)
    np.testing.assert_array_equal(
        points.resample(pts, 4, np.random.default_rng(0)),
        pts[np.random.default_rng(0).permutation(10)[:4]],
    )
