import os
import pathlib

import pytest

# Fast CPU compiles in tests (flax examples do the same).
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_disable_most_optimizations", True)

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


@pytest.fixture
def xla_optimized():
    """Full XLA optimisation inside one test: for a test that runs one compiled program
    hundreds of times, the run time saved outweighs the longer compile (the session trades
    the other way). Programs compiled here stay in jax's cache, optimised."""
    before = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", False)
    yield
    jax.config.update("jax_disable_most_optimizations", before)


@pytest.fixture(scope="session")
def shared_data() -> pathlib.Path:
    path = SHARED / "data"
    if not path.exists():
        pytest.skip("../shared/data is not present")
    return path


def pytest_addoption(parser):
    parser.addoption("--heavy", action="store_true", help="run tests marked heavy (minutes each)")


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "heavy: minutes-long checks, run with --heavy or DPCGJAX_HEAVY=1"
    )


def pytest_collection_modifyitems(config, items):
    if config.getoption("--heavy") or os.environ.get("DPCGJAX_HEAVY") == "1":
        return
    skip = pytest.mark.skip(reason="heavy: pass --heavy or set DPCGJAX_HEAVY=1")
    for item in items:
        if "heavy" in item.keywords:
            item.add_marker(skip)
