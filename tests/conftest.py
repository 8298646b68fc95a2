import os
import pathlib
import shutil
import tempfile

import pytest

# Fast CPU compiles in tests (flax examples do the same); through the environment so that the
# subprocesses tests start (CLI, notebook kernel, two-device and two-process runs) compile fast too.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")


def _share_compiled_programs() -> str | None:
    """One persistent compilation cache for the whole run, made here in the first process (the
    xdist controller) and inherited through the environment by the workers and by every
    subprocess a test starts: the same programs (the tiny model's steps, the CLI's evaluations)
    compile once instead of once per worker, test and child. An existing
    JAX_COMPILATION_CACHE_DIR is used as it is (and kept). Returns the folder made, if any."""
    if "JAX_COMPILATION_CACHE_DIR" in os.environ:
        return None
    path = tempfile.mkdtemp(prefix="dpcgjax-test-jax-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = path
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.1")
    return path


_CACHE_MADE = _share_compiled_programs()

import jax  # it reads JAX_DISABLE_MOST_OPTIMIZATIONS above

REPO = pathlib.Path(__file__).resolve().parents[1]
# Real inputs kept in the repository: PCN's demo scans (what the README completes) and the
# test-only files (meshes, the PCN and KITTI split files); each folder has its LICENSE.
EXAMPLE_SCANS = REPO / "examples" / "scans"
DATA_FILES = REPO / "tests" / "data_files"


@pytest.fixture
def xla_optimized():
    """Full XLA optimisation inside one test: for a test that runs one compiled program
    hundreds of times, the run time saved outweighs the longer compile (the rest of the
    run trades the other way). Programs compiled here stay in jax's cache, optimised."""
    before = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", False)
    yield
    jax.config.update("jax_disable_most_optimizations", before)


@pytest.fixture(scope="session")
def example_scans() -> pathlib.Path:
    """examples/scans: the four PCN demo scans (airplane, car, chair, lamp .pcd)."""
    return EXAMPLE_SCANS


@pytest.fixture(scope="session")
def data_files() -> pathlib.Path:
    """tests/data_files: meshes/*.ply and pcn_meta/ (PCN.json, KITTI.json, ...)."""
    return DATA_FILES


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


def pytest_unconfigure(config):
    if _CACHE_MADE is not None:  # only the process that made the folder removes it
        shutil.rmtree(_CACHE_MADE, ignore_errors=True)


@pytest.fixture(scope="session")
def tiny_weights():
    """Untrained tiny ED and G parameters with their configs: (ed, ed_cfg, g, gan_cfg)."""
    from dpcgjax import config as C
    from dpcgjax.train.states import create_gan_state, create_train_state

    ed_cfg, gan_cfg = C.preset("tiny")
    ed_params = create_train_state(ed_cfg, jax.random.key(0)).params
    g_params = create_gan_state(gan_cfg, ed_cfg.model.gfv_dim, jax.random.key(1)).g.params
    return ed_params, ed_cfg, g_params, gan_cfg
