"""The override parser of the three trainers: a flag given is a value, 0 included; a value
that is not valid ends the command with one line."""

import argparse
import dataclasses

import pytest

from dpcgjax.train import classifier, ed, gan
from dpcgjax.train.flags import Override, add_overrides, apply_overrides, count


@dataclasses.dataclass(frozen=True)
class _Cfg:
    warmup: int = 5
    steps: int = 10
    name: str = "x"

    def __post_init__(self):
        if self.warmup > self.steps:
            raise ValueError(f"warmup must be at most steps={self.steps}, got {self.warmup}")


_OVERRIDES = (
    Override("--warmup", "warmup", count(0)),
    Override("--steps", "steps", count(1)),
    Override("--name", "name"),
)


def _parse(argv):
    p = argparse.ArgumentParser(prog="train-x")
    add_overrides(p, _OVERRIDES)
    return apply_overrides(_Cfg(), p.parse_args(argv), _OVERRIDES, p)


def _fails(argv, capsys, parse=_parse):
    with pytest.raises(SystemExit) as e:
        parse(argv)
    err = capsys.readouterr().err.strip().splitlines()
    return e.value.code, err[-1]


def test_a_zero_or_empty_flag_is_a_value_and_an_absent_one_keeps_the_preset():
    assert _parse([]) == _Cfg()
    assert _parse(["--warmup", "0"]) == _Cfg(warmup=0)
    assert _parse(["--name", ""]) == _Cfg(name="")
    assert _parse(["--steps", "3", "--warmup", "0"]) == _Cfg(warmup=0, steps=3)


def test_an_invalid_count_or_a_value_the_config_refuses_is_one_line(capsys):
    code, line = _fails(["--steps", "0"], capsys)
    assert code == 2 and "--steps" in line and "at least 1, got 0" in line
    code, line = _fails(["--warmup", "-1"], capsys)
    assert code == 2 and "--warmup" in line and "at least 0, got -1" in line
    code, line = _fails(["--steps", "3"], capsys)  # warmup 5 > steps 3: __post_init__ refuses
    assert code == 2 and line.startswith("train-x: error: warmup must be at most steps=3")


def test_the_trainers_pass_a_zero_on_and_refuse_an_invalid_zero_in_one_line(capsys):
    args = ed.parse_args(["--config", "cpu-fast", "--start-step", "0", "--init-from", "cpu"])
    at_800 = dataclasses.replace(ed.config_from_args(args), start_step=800)
    assert apply_overrides(at_800, args, ed.OVERRIDES).start_step == 0
    parser = ed.build_parser()

    def ed_parse(argv):
        return ed.config_from_args(parser.parse_args(argv), parser)

    for argv in (["--lr-decay-steps", "0"], ["--train-grid", "0"], ["--batch-size", "0"]):
        code, line = _fails(argv, capsys, ed_parse)
        assert code == 2 and argv[0] in line and "at least 1, got 0" in line
    # a start step without weights to start from: the config's own check, in one line
    code, line = _fails(["--start-step", "5"], capsys, ed_parse)
    assert code == 2 and "start_step continues a run from weights" in line
    for main in (gan.main, classifier.main):
        flag = "--epochs" if main is gan.main else "--steps"
        code, line = _fails(["--config", "tiny", flag, "0"], capsys, main)
        assert code == 2 and flag in line and "at least 1, got 0" in line


def test_a_yes_or_no_switch_sets_the_gan_recipe_either_way_and_refuses_other_words(capsys):
    """--residual takes yes/no (so a preset's True can be turned off), --coarse-weight a
    number the config checks: each wrong value is one line."""
    p = argparse.ArgumentParser(prog="train-gan")
    add_overrides(p, gan.OVERRIDES)
    _, cfg = gan.C.preset("cpu-fast")
    on = apply_overrides(
        cfg, p.parse_args(["--residual", "yes", "--coarse-weight", "0"]), gan.OVERRIDES, p
    )
    assert on.residual is True and on.coarse_weight == 0.0
    off = apply_overrides(on, p.parse_args(["--residual", "No"]), gan.OVERRIDES, p)
    assert off.residual is False
    code, line = _fails(["--config", "tiny", "--residual", "maybe"], capsys, gan.main)
    assert code == 2 and "--residual" in line and "expected yes or no" in line
    code, line = _fails(["--config", "tiny", "--coarse-weight", "-1"], capsys, gan.main)
    assert code == 2 and "coarse_weight must be >= 0" in line
