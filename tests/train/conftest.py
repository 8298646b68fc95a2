import dataclasses

import pytest

from dpcgjax import config as C


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    """A real synthetic build, as small as the builder allows: 3 models in each of 3 categories."""
    from dpcgjax.data.build import build

    root = tmp_path_factory.mktemp("tinydata") / "synthetic"
    return build(
        root,
        per_category=3,
        seed=0,
        workers=1,
        categories=("airplane", "chair", "table"),
        progress=False,
    )


@pytest.fixture(scope="session")
def tiny_ed_cfg(tiny_root):
    cfg, _ = C.preset("tiny")
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, root=str(tiny_root)))


@pytest.fixture(scope="session")
def tiny_ed_run(tmp_path_factory, tiny_ed_cfg):
    """A finished tiny encoder-decoder run (its workdir), shared by the GAN tests."""
    from dpcgjax.train import ed

    workdir = tmp_path_factory.mktemp("ed-tiny")
    ed.train_and_evaluate(tiny_ed_cfg, workdir)
    return workdir


@pytest.fixture
def main_fails(capsys):
    """Runs a command's `main(argv)`, which must exit: its exit code and last stderr line."""

    def run(main, argv):
        with pytest.raises(SystemExit) as e:
            main(argv)
        err = capsys.readouterr().err.strip().splitlines()
        return e.value.code, err[-1] if err else ""

    return run
