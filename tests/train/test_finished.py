"""`trainer.finished`: which run folders hold a run whose plan has ended. The folders are laid
out by hand (a digit-named checkpoint folder, config.json, summary.json) as the trainer
writes them."""

import json

import pytest

from dpcgjax.train import trainer


def _run(tmp_path, steps=(), config=None, summary=None):
    for s in steps:
        (tmp_path / "checkpoints" / str(s)).mkdir(parents=True)
    if config is not None:
        (tmp_path / "config.json").write_text(json.dumps(config))
    if summary is not None:
        (tmp_path / "summary.json").write_text(json.dumps(summary))
    return tmp_path


@pytest.mark.parametrize(
    "steps, config, summary, expected",
    [
        ((), {"num_steps": 10}, {"step": 10}, False),  # no checkpoint at all
        ((5, 10), {"num_steps": 10}, {"step": 10}, True),  # ran to its plan's end
        ((5,), {"num_steps": 10}, None, False),  # interrupted: no summary
        ((10,), {"num_steps": 10}, None, True),  # killed after its last save
        ((5, 10), {"num_steps": 20}, {"step": 10}, False),  # --steps grew past the summary
        ((10,), {"num_steps": 10}, {"step": 10, "stopped": "time limit"}, False),
        ((3,), {"epochs": 2}, {"step": 3}, True),  # planned in epochs: the summary decides
        ((3,), {"epochs": 2}, None, False),
        ((3,), {"epochs": 2}, {"step": 3, "stopped": "time limit"}, False),
        ((7,), None, None, True),  # a bare imported checkpoint
    ],
)
def test_finished_only_where_the_plan_ended(tmp_path, steps, config, summary, expected):
    assert trainer.finished(_run(tmp_path, steps, config, summary)) is expected
