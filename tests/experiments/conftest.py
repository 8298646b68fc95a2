"""The experiments' shared fixture: a tiny synthetic build, a tiny KITTI-format set and tiny
ED/GAN runs, made once per session."""

from types import SimpleNamespace

import pytest

from experiments import registry
from tests.experiments.tables import EVAL_POINTS


@pytest.fixture(scope="session")
def env(tmp_path_factory):
    from dpcgjax.data.build import build
    from dpcgjax.data.kitti import build_kitti

    tmp = tmp_path_factory.mktemp("experiments")
    root = build(
        tmp / "data",
        per_category=3,
        seed=0,
        workers=1,
        categories=("airplane", "car", "chair"),
        progress=False,
    )
    kitti_root = tmp / "kitti"
    build_kitti(kitti_root, 2, 3, seed=0, progress=False)
    runs = registry.Runs(preset="tiny", root=tmp / "runs", data=str(root))
    registry.ensure_gan(runs)  # trains the tiny N-DPC and its GAN once for every test below

    def argv(out: str, eval_points: bool = True) -> list[str]:
        return [
            "--config",
            "tiny",
            "--runs",
            str(runs.root),
            "--data",
            str(root),
            "--out",
            str(tmp / out),
            "--models",
            "ned,dpcg",
        ] + (["--eval-points", str(EVAL_POINTS)] if eval_points else [])

    return SimpleNamespace(tmp=tmp, root=root, kitti=kitti_root, runs=runs, argv=argv)
