"""Which runs the experiments take as finished: a run stopped by its time limit is resumed, never
read as if its plan had ended."""

import json

from dpcgjax.train import trainer
from experiments import registry, train_all


def test_a_time_limited_run_is_resumed_not_taken_as_finished(tmp_path):
    from dpcgjax.data.build import build
    from dpcgjax.train import ed

    root = build(tmp_path / "data", per_category=3, seed=0, workers=1,
                 categories=("airplane", "car", "chair"), progress=False)  # fmt: skip
    runs = registry.Runs(preset="tiny", root=tmp_path / "runs", data=str(root))
    workdir = runs.ed_dir("fc")
    summary = ed.train_and_evaluate(runs.ed_config("fc"), workdir, time_limit_s=1e-6)
    assert summary["step"] < runs.ed_config("fc").num_steps and "stopped" in summary
    assert not trainer.finished(workdir)
    job = next(j for j in train_all.jobs(runs) if j.name == "ed-fc")
    assert train_all.status(job).startswith("resumes")

    assert registry.ensure_ed(runs, "fc") == workdir  # goes on to the plan's end
    done = json.loads((workdir / "summary.json").read_text())
    assert done["step"] == runs.ed_config("fc").num_steps and "stopped" not in done
    assert trainer.finished(workdir) and train_all.status(job) == "done"
