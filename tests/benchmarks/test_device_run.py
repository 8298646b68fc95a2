"""benchmarks.device_run: the dry run end to end, a worker killed past its deadline or crashed,
and the pieces the GPU run leans on (the checks against their references, the batch sizing,
the wheel install, the summary writer on partial records)."""

import base64
import dataclasses
import hashlib
import importlib
import json
import os
import pathlib
import re
import subprocess
import sys
import zipfile

import jax
import numpy as np
import pytest

from benchmarks import device_run as D
from dpcgjax import config as C

REPO = pathlib.Path(__file__).resolve().parents[2]


def make_wheel(dest: pathlib.Path, name: str, tag: str = "py3-none-any") -> pathlib.Path:
    """A one-module wheel (`import <name>` gives VALUE = 41), with a valid RECORD."""
    dist = f"{name}-0.1.dist-info"
    files = {
        f"{name}/__init__.py": b"VALUE = 41\n",
        f"{dist}/METADATA": f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n".encode(),
        f"{dist}/WHEEL": (
            f"Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\nTag: {tag}\n"
        ).encode(),
    }
    record = []
    for path, data in files.items():
        digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
        record.append(f"{path},sha256={digest},{len(data)}")
    files[f"{dist}/RECORD"] = ("\n".join([*record, f"{dist}/RECORD,,"]) + "\n").encode()
    dest.mkdir(parents=True, exist_ok=True)
    wheel = dest / f"{name}-0.1-{tag}.whl"
    with zipfile.ZipFile(wheel, "w") as z:
        for path, data in files.items():
            z.writestr(path, data)
    return wheel


def run_device(tmp_path: pathlib.Path, *args: str, env: dict | None = None, timeout=600):
    out, work = tmp_path / "out", tmp_path / "work"
    cmd = [sys.executable, "-m", "benchmarks.device_run", "--out", str(out), "--work", str(work)]
    done = subprocess.run(
        [*cmd, "--commit", "test", *args],
        cwd=REPO,
        env=dict(os.environ, **(env or {})),
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    return json.loads((out / "device" / "summary.json").read_text()), out / "device", done


@pytest.mark.slow
def test_dry_run_runs_every_stage_and_writes_what_comes_back(tmp_path):
    make_wheel(tmp_path / "wheels", "dpcgjax_probe_wheel")
    # the default dry-run budget (300 s: a cap for a busy machine, not what it takes)
    summary, dest, done = run_device(
        tmp_path, "--dry-run", "--wheelhouse", str(tmp_path / "wheels")
    )
    stages = summary["stages"]
    assert list(stages) == list(D.STAGES)
    assert {k: v["status"] for k, v in stages.items()} == dict.fromkeys(D.STAGES, "ok"), stages
    assert summary["wall_s"] < D.DRY_BUDGET_S and summary["commit"] == "test" and summary["dry_run"]

    probe = stages["setup"]["install"]["packages"]["dpcgjax-probe-wheel"]
    assert probe["action"] == "installed"
    assert probe["imports_from"].startswith(str(tmp_path / "work" / "site"))
    assert stages["setup"]["jax"]["backend"] == "cpu" and stages["setup"]["pip_list"]

    check = stages["correctness"]
    assert (
        check["passed"] and check["ed"]["highest"]["passed"] and check["gan"]["highest"]["passed"]
    )
    assert check["ed"]["highest"]["grad_rel_l2"] == 0.0  # both sides on the one CPU
    assert check["chamfer"]["passed"] and check["chamfer"]["rel"] < D.TOL["chamfer_rel"]

    steps = stages["speed"]["steps"]
    tiny, _ = C.preset("tiny")
    assert [(r["precision"], r["batch"], bool(r.get("largest_batch"))) for r in steps] == [
        ("float32", tiny.batch_size, False),
        ("float32", 2 * tiny.batch_size, True),
    ]
    assert all(r["samples_per_s"] > 0 and 0 < r["mfu_model"] < 1 for r in steps)
    assert set(stages["speed"]["peaks"]) == {"float32_highest", "float32", "bfloat16"}
    assert stages["speed"]["inference"][0]["n_dense"] == tiny.model.n_dense

    assert stages["data"]["per_category"] == 3
    train = stages["train"]
    assert train["step"] == tiny.num_steps and train["test"]["trained"]["emd_x10"] > 0
    assert summary["bars"]["gpu_equals_cpu_within_tolerance"] is True
    assert summary["bars"]["step_samples_per_s"] == steps[0]["samples_per_s"]

    # What the device tool brings back: at most 8 files of 16 MiB, plain names.
    files = sorted(p.name for p in dest.iterdir())
    assert files == sorted(
        ["summary.json", "table.md", "log.txt", "metrics.jsonl", "curves.png", "test-split.png",
         "tiny-ed.npz"]
    )  # fmt: skip
    assert all(re.fullmatch(r"[A-Za-z0-9._-]+", f) for f in files)
    assert all((dest / f).stat().st_size < 16 * 2**20 for f in files)
    with np.load(dest / "tiny-ed.npz") as z:
        assert all(z[k].dtype == np.float16 for k in z.files if k != "__meta__")
    from dpcgjax.api import load_weights

    params, cfg = load_weights(dest / "tiny-ed.npz")[:2]
    assert cfg.model == tiny.model and cfg.data.root == stages["data"]["root"]
    table = (dest / "table.md").read_text()
    assert "## Correctness" in table and "## Speed" in table and "## Training" in table
    assert "[device-run] train: ok" in done.stdout


@pytest.mark.slow
@pytest.mark.parametrize("fault, status", [("speed:hang", "timed out"), ("speed:crash", "crashed")])
def test_a_stage_that_hangs_or_crashes_loses_only_itself(tmp_path, fault, status):
    summary, _, _ = run_device(
        tmp_path, "--dry-run", "--budget", "60", "--stages", "speed,data",
        env={D.FAULT_ENV: fault},
    )  # fmt: skip
    speed, data = summary["stages"]["speed"], summary["stages"]["data"]
    assert speed["status"] == status, speed
    assert any(status in e or "killed" in e or "exited" in e for e in speed["errors"])
    # a new worker went on with the next stage
    assert data["status"] in ("ok", "skipped", "timed out") and data["started"] > speed["started"]
    assert summary["wall_s"] < 60 + D.GRACE_S


def test_fit_batch_from_the_compiled_memory():
    mib = 2**20
    # state 100 MiB, donated (aliased); at batch 24: 240 MiB of inputs and activations
    mem = {"argument": 100 * mib + 40 * mib, "output": 100 * mib, "alias": 100 * mib,
           "temp": 200 * mib, "generated_code": 0}  # fmt: skip
    batch, note = D.fit_batch(mem, 100 * mib, 24, 10_000 * mib, cap=4096)
    per_sample = 240 / 24  # MiB
    assert batch == int((0.85 * 10_000 - 100) / per_sample) // 8 * 8 and "10.0 MiB" in note
    assert D.fit_batch(mem, 100 * mib, 24, 10_000 * mib, cap=512)[0] == 512
    assert D.fit_batch(mem, 100 * mib, 24, 300 * mib, cap=512)[0] == 24  # never below the batch
    assert D.fit_batch(None, 100 * mib, 24, None, cap=512)[0] == 48  # the CPU: no limit known


def test_tree_errors():
    b = {"w": np.ones(4), "b": np.full(2, 2.0)}
    a = {"w": np.ones(4), "b": np.array([2.0, 2.3])}
    assert D.tree_rel_error(b, b) == 0.0
    assert D.tree_rel_error(a, b) == pytest.approx(0.3 / np.sqrt(4 + 8))
    assert D.worst_leaf(a, b) == ("['b']", pytest.approx(0.3 / np.sqrt(8)))
    assert D.tree_rel_error({"w": np.array([np.nan])}, {"w": np.ones(1)}) == float("inf")
    assert D.rel(1.0, float("nan")) == float("inf")


def test_chamfer_check_against_ckdtree_passes_and_catches_a_wrong_search(monkeypatch):
    assert D.check_chamfer(512)["passed"]
    chamfer_mod = importlib.import_module("dpcgjax.losses.chamfer")  # the package's `chamfer` is
    # the function
    real = chamfer_mod.nearest_sq_dists

    def off_by_one(x, y, **kw):  # a search that misses the nearest point of one query
        d1, d2 = (np.array(d) for d in real(x, y, **kw))
        d1[0, 7] += 1e-4
        return d1, d2

    monkeypatch.setattr(chamfer_mod, "nearest_sq_dists", off_by_one)
    bad = D.check_chamfer(512)
    assert not bad["passed"] and bad["max_excess_distance"] > D.TOL["tie_abs"]


def test_step_check_fails_when_the_steps_differ():
    """The comparison of two ED steps is not vacuous: from other parameters it fails."""
    from benchmarks.bench_train import make_batch
    from dpcgjax.train.ed import create_train_state, make_train_step

    tiny, _ = C.preset("tiny")
    cfg = dataclasses.replace(tiny, batch_size=2)
    cpu = jax.devices("cpu")[0]
    same, ref = D.check_ed_step(cfg, cpu, cpu, "highest")
    assert D.step_verdict(same, ("loss",), D.TOL) and same["grad_rel_l2"] == 0.0
    batch = make_batch(2, cfg.data.n_input, cfg.n_gt, seed=4)
    other = jax.device_get(create_train_state(cfg, jax.random.key(1)))
    reference = D.on_device(make_train_step(cfg, "brute"), other, batch, cpu, "highest")
    differ, _ = D.check_ed_step(cfg, cpu, cpu, "highest", reference)
    assert not D.step_verdict(differ, ("loss",), D.TOL) and differ["grad_rel_l2"] > 0.1


def test_install_wheels_installs_what_fits_and_reports_what_does_not(tmp_path):
    wheels = tmp_path / "wheels"
    make_wheel(wheels, "dpcgjax_probe_wheel")
    make_wheel(wheels, "dpcgjax_other_wheel", tag="cp27-cp27mu-manylinux1_x86_64")
    rec = D.install_wheels(wheels, tmp_path / "site", everything=False)
    probe, other = rec["packages"]["dpcgjax-probe-wheel"], rec["packages"]["dpcgjax-other-wheel"]
    assert probe["action"] == "installed" and (tmp_path / "site" / "dpcgjax_probe_wheel").is_dir()
    assert other["action"] == "no wheel for this Python (missing)"
    assert rec["status"] == "failed"  # a package this Python lacks stays missing
    assert D.install_wheels(tmp_path / "none", tmp_path / "site", False)["status"] == "skipped"


def test_summary_and_table_from_partial_records(tmp_path):
    """The writer never fails on what a killed stage left: missing stages and fields."""
    plan = {"stages": list(D.STAGES), "commit": "c", "started": "s", "budget_s": 480.0,
            "t0": D.now_s(), "dry_run": False}  # fmt: skip
    parts = tmp_path / "parts"
    D.write_json(parts / "setup.json", {"status": "ok", "gpus": [{"name": "NVIDIA H100", "driver":
                 "580", "memory_mib": "81559"}]})  # fmt: skip
    D.write_json(parts / "speed.json", {"status": "timed out", "peaks": {"float32": 4e14}})
    summary = D.collect(plan, parts)
    assert summary["stages"]["train"] == {"status": "not run"}
    assert summary["bars"]["gpu_name"] == "NVIDIA H100"
    assert set(summary["bars"].values()) == {"NVIDIA H100", None}
    table = D.format_table(summary)
    assert "| speed | timed out |" in table and "float32 400.0" in table


def test_stage_deadlines_keep_time_for_the_later_stages():
    plan = {"stages": list(D.STAGES), "budget_s": 100.0, "deadline": 1096.0, "dry_run": False}
    assert D.stage_deadline(plan, "correctness", 1000.0) == pytest.approx(1020.0)
    # late: the speed stage ends where data and train's kept time begins
    assert D.stage_deadline(plan, "speed", 1070.0) == pytest.approx(1096.0 - 19.0)
    assert D.stage_deadline(plan, "train", 1050.0) == 1096.0


@pytest.mark.parametrize(
    "args, message",
    [(["--stages", "speed,bogus"], "--stages: unknown ['bogus']"), (["--budget", "0"], "> 0")],
)
def test_bad_arguments_give_one_line(args, message):
    done = subprocess.run(
        [sys.executable, "-m", "benchmarks.device_run", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2 and message in done.stderr and "Traceback" not in done.stderr


def test_mixed_precision_config_where_the_model_config_has_it():
    paper, _ = C.preset("paper")
    if not hasattr(paper.model, "matmul_dtype"):
        pytest.skip("ModelConfig has no matmul_dtype at this commit")
    mixed = D.mixed_config(paper)
    assert mixed.model.matmul_dtype == "bfloat16" and paper.model.matmul_dtype == "float32"
    assert dataclasses.replace(mixed.model, matmul_dtype="float32") == paper.model

    @dataclasses.dataclass(frozen=True)
    class Older:  # a config from before the field
        model: object

    assert D.mixed_config(Older(model=object())) is None


def test_certified_emd_record():
    """The GPU run's EMD measurement (the dry run leaves it out) against its own bounds."""
    r = D.certified_emd(256)
    assert r["lower"] <= r["value"] == r["upper"] and 0 <= r["gap"] < 0.01
    assert r["first_call_s"] > 0 and r["second_call_s"] > 0
