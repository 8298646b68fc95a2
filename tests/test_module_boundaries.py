"""The shape of the code: every module of dpcgjax sits in a layer of the import contract, no
module reaches into another's private names, and every file fits in a head (600 lines)."""

import ast
import pathlib
import tomllib

REPO = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("dpcgjax", "experiments")
MAX_LINES = 600


def _sources():
    for package in PACKAGES:
        yield from sorted((REPO / package).rglob("*.py"))


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _layered_modules() -> set[str]:
    contracts = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["importlinter"]
    layers = next(c for c in contracts["contracts"] if c["type"] == "layers")["layers"]
    return {m.strip() for layer in layers for m in layer.split("|")}


def test_every_module_of_the_package_is_in_a_layer():
    """A module of dpcgjax outside every layer would be free to import anything above it."""
    layered = _layered_modules()
    outside = []
    for path in (REPO / "dpcgjax").rglob("*.py"):
        name = _module_name(path)
        if name == "dpcgjax":
            continue
        parts = name.split(".")
        ancestors = {".".join(parts[:i]) for i in range(2, len(parts) + 1)}
        if not ancestors & layered and not any(m.startswith(name + ".") for m in layered):
            outside.append(name)
    assert "experiments" in layered
    assert not outside, outside


def test_no_module_imports_a_private_name_of_another():
    found = []
    for path in _sources():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                if not node.module.startswith(PACKAGES):
                    continue
                for alias in node.names:
                    if alias.name.startswith("_") and not alias.name.startswith("__"):
                        rel = path.relative_to(REPO)
                        found.append(f"{rel}:{node.lineno}: {node.module}.{alias.name}")
    assert not found, found


def test_every_file_fits_in_600_lines():
    long = {
        str(p.relative_to(REPO)): n
        for p in _sources()
        if (n := len(p.read_text().splitlines())) > MAX_LINES
    }
    assert not long, long
