"""benchmarks.emd_test_pairs: one line per kind, its bracket within the gap asked for."""

import re

import pytest

from benchmarks import emd_test_pairs
from benchmarks.emd_stages import parse_options


def test_prints_each_kind_with_a_bracket_within_the_gap(capsys):
    emd_test_pairs.main(["surface", "blob", "--n", "256", "--gap", "0.01"])
    lines = [
        ln for ln in capsys.readouterr().out.splitlines() if ln.split(":")[0] in ("surface", "blob")
    ]
    assert [ln.split(":")[0] for ln in lines] == ["surface", "blob"]
    for ln in lines:
        lower, upper, bracket = (
            float(v) for v in re.findall(r"(?:lower|upper|bracket) ([\d.]+)", ln)
        )
        assert 0 < lower <= upper and bracket <= 1.0


def test_options_parse_bools_and_refuse_unknown_names():
    assert parse_options(["path_repair=0"]).path_repair is False
    assert parse_options(["path_repair=1", "k_grow=64"]).k_grow == 64
    for bad in (["path_repair=maybe"], ["no_such=1"], ["k_grow=6.4"]):
        with pytest.raises(SystemExit):
            parse_options(bad)
