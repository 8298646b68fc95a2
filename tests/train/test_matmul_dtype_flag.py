"""The matmuls' precision is the machine's choice: a flag sets it, a resume may change it, and a
CPU without native bfloat16 is detected from its flags."""

import dataclasses
import json

import pytest

from dpcgjax import config as C
from dpcgjax.models.layers import cpu_has_native_bfloat16
from dpcgjax.train import ed, loop

# Lines as /proc/cpuinfo prints them (trimmed): an AVX2-only EPYC, a Zen 4 EPYC and an Arm core.
AVX2_ONLY = "processor\t: 0\nflags\t\t: fpu sse sse2 avx avx2 fma\n"
ZEN4 = "processor\t: 0\nflags\t\t: fpu avx2 avx512f avx512_bf16 avx512_vnni\n"
NEOVERSE = "processor\t: 0\nFeatures\t: fp asimd sve bf16 i8mm\n"


@pytest.mark.parametrize(
    "cpuinfo, native",
    [(AVX2_ONLY, False), (ZEN4, True), (NEOVERSE, True), ("processor : 0\n", None)],
)
def test_native_bfloat16_is_read_from_the_cpu_flags(cpuinfo, native):
    assert cpu_has_native_bfloat16(cpuinfo) is native


def test_the_flag_sets_the_models_matmul_dtype_and_keeps_the_decoder():
    parser = ed.build_parser()
    args = parser.parse_args(["--config", "cpu-fast", "--matmul-dtype", "float32"])
    cfg = ed.config_from_args(args, parser)
    assert cfg.model.matmul_dtype == "float32"
    assert cfg.model == dataclasses.replace(C.preset("cpu-fast")[0].model, matmul_dtype="float32")
    args = parser.parse_args(["--config", "cpu", "--decoder", "fc", "--matmul-dtype", "bfloat16"])
    cfg = ed.config_from_args(args, parser)
    assert (cfg.model.decoder, cfg.model.matmul_dtype) == ("fc", "bfloat16")


def test_a_resume_may_change_the_matmul_dtype_but_not_the_recipe(tmp_path):
    saved = C.preset("cpu-fast")[0]
    (tmp_path / "config.json").write_text(json.dumps(dataclasses.asdict(saved)))
    moved = dataclasses.replace(
        saved, model=dataclasses.replace(saved.model, matmul_dtype="float32")
    )
    loop.check_resumable(tmp_path, moved, ed.read_config, ed.EDTask.extends)
    with pytest.raises(ValueError, match="lr is 5e-05 there, 0.0001 here"):
        loop.check_resumable(
            tmp_path, dataclasses.replace(moved, lr=1e-4), ed.read_config, ed.EDTask.extends
        )


def test_bfloat16_is_reported_emulated_only_on_a_cpu_without_it(monkeypatch):
    monkeypatch.setattr(ed, "cpu_has_native_bfloat16", lambda: False)
    assert ed.bfloat16_is_emulated("bfloat16")
    assert not ed.bfloat16_is_emulated("float32")
    monkeypatch.setattr(ed, "cpu_has_native_bfloat16", lambda: True)
    assert not ed.bfloat16_is_emulated("bfloat16")
    monkeypatch.setattr(ed, "cpu_has_native_bfloat16", lambda: None)  # unknown: no warning
    assert not ed.bfloat16_is_emulated("bfloat16")
