"""Runs are never corrupted or silently mixed: locks, signals, torn logs, changed settings."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax.training import train_state

from dpcgjax import config as C
from dpcgjax.train import ed, gan, loop

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@dataclasses.dataclass(frozen=True)
class _Cfg:
    width: int = 3
    lr: float = 1e-2
    steps: int = 6
    keep: int = 2


def _read(d):
    return _Cfg(**d)


def _state(cfg=_Cfg(), seed=0):
    params = {"w": jax.random.normal(jax.random.key(seed), (4, cfg.width))}
    return train_state.TrainState.create(apply_fn=None, params=params, tx=optax.adam(cfg.lr))


@jax.jit
def _step(state, batch):
    g = jax.grad(lambda p: jnp.mean((batch @ p["w"]) ** 2))(state.params)
    return state.apply_gradients(grads=g), {"loss": jnp.float32(0)}


def _batches():
    i = 0
    while True:
        yield jax.random.normal(jax.random.key(i), (2, 4))
        i += 1


def _spec(n=6, eval_every=3):
    return loop.LoopSpec(
        num_steps=n,
        batch_size=2,
        ckpt_every=100,
        eval_every=eval_every,
        meta={},
        postfix=lambda m: {},
    )


def _open(workdir, cfg=_Cfg(), **kw):
    return loop.open_run(workdir, cfg, _state(cfg), read_config=_read, extends=("steps",), **kw)


def _finished(workdir, cfg=_Cfg()):
    run = _open(workdir, cfg)
    loop.run_loop(
        _spec(cfg.steps),
        run.state,
        run.start,
        _step,
        _batches(),
        lambda s, k: ({"v": 1.0}, 1.0),
        run.ckpts,
        run.log,
    )
    run.ckpts.close()


# ---------------------------------------------------------------------------------------------
# Signals act between steps.


def _kill_self():
    os.kill(os.getpid(), signal.SIGTERM)


def test_sigterm_during_validation_keeps_that_steps_row_and_best(tmp_path):
    run = _open(tmp_path)

    def evaluate(s, step):
        if step == 3:
            _kill_self()
        return {"v": float(step)}, float(step)

    with pytest.raises(loop.Interrupted) as e:
        loop.run_loop(_spec(), run.state, 0, _step, _batches(), evaluate, run.ckpts, run.log)
    assert e.value.step == 3 and e.value.signum == signal.SIGTERM
    rows = loop.read_metrics(tmp_path / "metrics.jsonl")
    assert [r["step"] for r in rows if r["split"] == "val"] == [3]
    ck = loop.Checkpoints(tmp_path)
    assert ck.latest_step() == 3 and ck.best.best_step() == 3
    ck.close()
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_sigterm_inside_a_save_lets_it_finish(tmp_path):
    run = _open(tmp_path)
    real = run.ckpts.latest.save

    def save(*a, **kw):
        _kill_self()
        return real(*a, **kw)

    run.ckpts.latest.save = save
    spec = dataclasses.replace(_spec(), ckpt_every=2)
    with pytest.raises(loop.Interrupted) as e:
        loop.run_loop(
            spec, run.state, 0, _step, _batches(), lambda s, k: ({}, 0.0), run.ckpts, run.log
        )
    assert e.value.step == 2
    run = _open(tmp_path)
    assert run.start == 2
    run.ckpts.close()


def test_sigterm_inside_a_host_callback_is_no_xla_error(tmp_path):
    def host(x):
        _kill_self()
        return x

    @jax.jit
    def step(state, batch):
        batch = jax.pure_callback(host, jax.ShapeDtypeStruct(batch.shape, batch.dtype), batch)
        return _step(state, batch)

    run = _open(tmp_path)
    with pytest.raises(loop.Interrupted) as e:
        loop.run_loop(
            _spec(), run.state, 0, step, _batches(), lambda s, k: ({}, 0.0), run.ckpts, run.log
        )
    assert e.value.step == 1


# ---------------------------------------------------------------------------------------------
# One process per workdir.

HOLD = textwrap.dedent(
    """
    import sys, time
    from dpcgjax.train import loop
    lock = loop.WorkdirLock(sys.argv[1])
    print("locked", flush=True)
    time.sleep(120)
    """
)


def test_a_second_process_fails_with_one_line(tmp_path):
    env = dict(os.environ, PYTHONPATH=REPO)
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(tmp_path)], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(loop.WorkdirInUse, match=f"pid {holder.pid}") as e:
            _open(tmp_path)
        assert "\n" not in str(e.value)
        assert not (tmp_path / "config.json").exists()
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "dpcgjax.train.ed",
                "--config",
                "tiny",
                "--workdir",
                str(tmp_path),
            ],
            capture_output=True,
            text=True,
            env=env,
            timeout=300,
            cwd=tmp_path,
        )
        assert (
            out.returncode == 2 and out.stderr.strip().count("\n") == 0 and "in use" in out.stderr
        )
    finally:
        holder.kill()
        holder.wait()
    _open(tmp_path).ckpts.close()  # the kernel released the dead holder's lock


def test_the_lock_is_released_on_close_and_taken_over_within_a_process(tmp_path):
    run = _open(tmp_path)
    run.ckpts.close()
    run = _open(tmp_path)  # a run that failed without closing must not lock its own process out
    again = _open(tmp_path)
    again.ckpts.close()


# ---------------------------------------------------------------------------------------------
# The metrics log.


def test_a_torn_last_line_is_dropped_on_resume(tmp_path, capsys):
    path = tmp_path / "metrics.jsonl"
    path.write_text(
        '{"step": 1, "split": "train"}\n{"step": 2, "split": "train"}\n{"step": 3, "spl'
    )
    log = loop.MetricsLog(path, resume_step=3)
    assert "torn last line" in capsys.readouterr().err
    log.write(3, "train", {"loss": 1.0})
    assert [r["step"] for r in loop.read_metrics(path)] == [1, 2, 3]
    path.write_text('{"step": 1}\n{"st\n{"step": 3}\n')
    with pytest.raises(ValueError, match="metrics.jsonl: line 2"):
        loop.MetricsLog(path, resume_step=3)


# ---------------------------------------------------------------------------------------------
# Settings on resume.


def test_a_changed_setting_is_refused_naming_it_and_the_run_is_left_alone(tmp_path):
    _finished(tmp_path)
    before = (tmp_path / "config.json").read_bytes()
    with pytest.raises(ValueError, match="lr is 0.01 there, 0.02 here") as e:
        _open(tmp_path, _Cfg(lr=2e-2))
    assert "\n" not in str(e.value)
    assert (tmp_path / "config.json").read_bytes() == before
    run = _open(tmp_path, _Cfg(steps=9))  # more steps only extend the run
    assert run.start == 6
    run.ckpts.close()
    assert json.loads((tmp_path / "config.json").read_text())["steps"] == 9


def test_a_checkpoint_that_does_not_fit_leaves_config_json(tmp_path):
    _finished(tmp_path)
    (tmp_path / "config.json").unlink()  # nothing left to compare: restoring is the check
    with pytest.raises(ValueError, match="does not fit"):
        _open(tmp_path, _Cfg(width=5))
    assert not (tmp_path / "config.json").exists()


def test_cli_turns_known_errors_into_one_line_and_status_2(tmp_path, capsys):
    def bad():
        raise ValueError("bad setting")

    with pytest.raises(SystemExit) as e:
        loop.cli(bad, tmp_path, "train-x")
    assert e.value.code == 2 and capsys.readouterr().err.strip() == "train-x: error: bad setting"

    def stopped():
        raise loop.Interrupted(7, signal.SIGTERM)

    with pytest.raises(SystemExit) as e:
        loop.cli(stopped, tmp_path, "train-x")
    assert e.value.code == 128 + signal.SIGTERM and "step 7" in capsys.readouterr().err


def test_cli_serves_a_command_that_trains_nothing(capsys):
    """Without a workdir: the listed errors are one line and status 2 (the prefix optional),
    an interrupt is one line and 128 + its signal, and an unlisted error goes through."""

    def missing():
        raise FileNotFoundError("no such run")

    with pytest.raises(SystemExit) as e:
        loop.cli(missing, prog="dpcgjax", errors=(ValueError, OSError))
    assert e.value.code == 2 and capsys.readouterr().err == "dpcgjax: error: no such run\n"
    with pytest.raises(SystemExit) as e:
        loop.cli(missing)
    assert e.value.code == 2 and capsys.readouterr().err == "error: no such run\n"

    def stopped():
        raise KeyboardInterrupt

    with pytest.raises(SystemExit) as e:
        loop.cli(stopped, prog="dpcgjax")
    assert e.value.code == 128 + signal.SIGINT
    assert capsys.readouterr().err == "\ndpcgjax: interrupted\n"

    def trained_then_stopped():  # an experiment whose training run was stopped by SIGTERM
        raise loop.Interrupted(12, signal.SIGTERM)

    with pytest.raises(SystemExit) as e:
        loop.cli(trained_then_stopped)
    assert e.value.code == 128 + signal.SIGTERM
    err = capsys.readouterr().err
    assert err.count("\n") == 2 and "step 12 of a training run is saved" in err
    assert err.startswith("\ninterrupted: the checkpoint")  # no program name: no prefix
    with pytest.raises(FileNotFoundError):
        loop.cli(missing, prog="dpcgjax", errors=(ValueError,))
    assert capsys.readouterr().err == ""


def test_ed_refuses_another_data_root_on_resume(tmp_path, tiny_ed_cfg):
    short = dataclasses.replace(tiny_ed_cfg, num_steps=2, eval_every=2, ckpt_every=2)
    with mock.patch.object(ed, "evaluate", wraps=ed.evaluate) as spy:
        ed.train_and_evaluate(short, tmp_path)
    assert spy.call_count == 1  # the loop's evaluation of the last step is the final one
    before = (tmp_path / "config.json").read_bytes()
    other = dataclasses.replace(
        short, data=dataclasses.replace(short.data, root=str(tmp_path / "elsewhere"))
    )
    with pytest.raises(ValueError, match="data.root"):
        ed.train_and_evaluate(other, tmp_path)
    assert (tmp_path / "config.json").read_bytes() == before


def test_one_mask_seed_rule():
    from dpcgjax.evaluation import masked_inputs as masked

    completes = np.random.default_rng(0).normal(size=(2, 500, 3)).astype(np.float32)
    for ratio in (0.29, 0.57, 0.58, 0.8):
        ours, _, _ = gan.masked_items(completes, np.zeros(2), ratio, seed=0)
        for a, b in zip(ours, masked(completes, ratio, seed=0)):
            np.testing.assert_array_equal(a, b)


def test_classifier_config_lives_in_config():
    from dpcgjax.data.pcn import CATEGORIES
    from dpcgjax.train import classifier as clf

    assert clf.ClassifierConfig is C.ClassifierConfig
    assert C.ClassifierConfig().n_classes == len(CATEGORIES)
    assert clf.preset("tiny") == C.classifier_preset("tiny")


# ---------------------------------------------------------------------------------------------
# The data build never re-runs the caller's script.

UNGUARDED = textwrap.dedent(
    """
    import sys
    from dpcgjax.data.build import build
    print("SCRIPT RAN", flush=True)
    build(sys.argv[1], per_category=3, workers=2, categories=("chair",), progress=False)
    """
)


def test_a_script_without_main_guard_runs_once(tmp_path):
    script = tmp_path / "train_me.py"
    script.write_text(UNGUARDED)
    env = dict(os.environ, PYTHONPATH=REPO)
    out = subprocess.run(
        [sys.executable, str(script), str(tmp_path / "data")],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.count("SCRIPT RAN") == 1
    assert (tmp_path / "data" / "PCN.json").exists()


def test_each_process_of_a_multi_host_job_takes_its_own_lock(tmp_path):
    """Process 1 of a job beside process 0 in one workdir is not refused; its own name still
    refuses a second job's process 1."""
    from unittest import mock

    first = loop.WorkdirLock(tmp_path)
    with mock.patch("jax.process_index", return_value=1):
        other = loop.WorkdirLock(tmp_path)
        assert other.path.name == ".lock-p1" and first.path.name == ".lock"
    other.release()
    first.release()


# ---------------------------------------------------------------------------------------------
# Counts, resumes and the files of a run (second audit).


def test_a_damaged_log_is_refused_before_config_json_is_rewritten(tmp_path):
    _finished(tmp_path)
    before = (tmp_path / "config.json").read_bytes()
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    lines[0] = lines[0][:9]
    (tmp_path / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match="metrics.jsonl: line 1"):
        _open(tmp_path, _Cfg(steps=9))
    assert (tmp_path / "config.json").read_bytes() == before


def test_a_shorter_count_is_refused_and_the_run_is_left_alone(tmp_path):
    _finished(tmp_path)
    before = (tmp_path / "config.json").read_bytes()
    with pytest.raises(ValueError, match="steps 3 would shorten it") as e:
        _open(tmp_path, _Cfg(steps=3))
    assert "\n" not in str(e.value)
    assert (tmp_path / "config.json").read_bytes() == before
    _open(tmp_path).ckpts.close()  # the same count still resumes


def test_an_empty_config_json_is_one_line_naming_it(tmp_path):
    _finished(tmp_path)
    (tmp_path / "config.json").write_text("")
    with pytest.raises(ValueError, match=r"config.json: not a readable JSON file"):
        _open(tmp_path)


def test_a_link_planted_as_the_lock_is_refused_and_its_target_kept(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    (tmp_path / "w").mkdir()
    (tmp_path / "w" / ".lock").symlink_to(victim)
    with pytest.raises(ValueError, match="not a plain lock file"):
        _open(tmp_path / "w")
    assert victim.read_text() == "precious"


def test_a_linked_config_json_is_replaced_not_written_through(tmp_path):
    _finished(tmp_path)
    victim = tmp_path.parent / f"{tmp_path.name}-victim.json"
    victim.write_text((tmp_path / "config.json").read_text())
    before = victim.read_bytes()
    (tmp_path / "config.json").unlink()
    (tmp_path / "config.json").symlink_to(victim)
    (tmp_path / "metrics.jsonl.tmp").symlink_to(victim)  # the log's old temporary name
    run = _open(tmp_path, _Cfg(steps=9))
    run.ckpts.close()
    assert victim.read_bytes() == before
    assert not (tmp_path / "config.json").is_symlink()
    assert json.loads((tmp_path / "config.json").read_text())["steps"] == 9


@pytest.mark.parametrize(
    "module, argv",
    [
        ("ed", ["--steps", "0"]),
        ("ed", ["--steps", "-5"]),
        ("ed", ["--lr-decay-steps", "-3"]),
        ("ed", ["--lr-decay-steps", "0"]),
        ("ed", ["--batch-size", "0"]),
        ("gan", ["--epochs", "0"]),
        ("gan", ["--epochs", "-1"]),
        ("gan", ["--chunk", "0"]),
        ("classifier", ["--steps", "0"]),
        ("classifier", ["--steps", "-2"]),
    ],
)
def test_counts_below_one_are_refused_in_one_line(module, argv, tmp_path, main_fails):
    from dpcgjax.train import classifier

    main = {"ed": ed.main, "gan": gan.main, "classifier": classifier.main}[module]
    trains = {"ed": "train_and_evaluate", "gan": "train_and_evaluate"}.get(
        module, "train_classifier"
    )
    target = {"ed": ed, "gan": gan, "classifier": classifier}[module]
    with mock.patch.object(target, trains, side_effect=AssertionError("trained")):
        code, line = main_fails(main, ["--config", "tiny", "--workdir", str(tmp_path), *argv])
    assert code == 2 and argv[0] in line and "at least 1" in line
    # argparse's refusals carry the same command name as every other trainer error
    assert line.startswith(f"train-{module}: error:"), line


def test_an_ed_data_flag_is_recorded_absolute(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = ed.config_from_args(ed.parse_args(["--config", "tiny", "--data", "pcn"]))
    assert cfg.data.root == str(tmp_path / "pcn")


def test_ensure_dataset_returns_an_absolute_root(tiny_root, monkeypatch):
    from dpcgjax.data.build import ensure_dataset

    monkeypatch.chdir(tiny_root.parent)
    with mock.patch("dpcgjax.data.build.is_built", return_value=True):
        root = ensure_dataset(tiny_root.name)
    assert root.is_absolute() and root == tiny_root.absolute()


def test_a_relative_data_record_not_found_here_is_refused_not_rebuilt(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg, _ = C.preset("tiny")
    with (
        mock.patch.object(loop, "read_meta", return_value={"data_root": "data/synthetic-n4-s0"}),
        mock.patch("dpcgjax.data.build.ensure_dataset", side_effect=AssertionError("built data")),
        pytest.raises(FileNotFoundError, match="relative to the folder it was trained in"),
    ):
        gan._ed_data_root(tmp_path / "E", cfg)
    assert not (tmp_path / "data").exists()


_HOLD_PLAIN = (
    "import fcntl, os, sys, time\n"
    "fd = os.open(os.path.join(sys.argv[1], '.lock'), os.O_RDWR | os.O_CREAT)\n"
    "fcntl.flock(fd, fcntl.LOCK_EX); os.write(fd, b'pid %d' % os.getpid())\n"
    "print('locked', flush=True); time.sleep(120)\n"
)


@pytest.mark.parametrize("module", ["ed", "gan", "classifier"])
def test_a_busy_workdir_is_reported_before_anything_is_built(module, tmp_path, main_fails):
    from dpcgjax.train import classifier

    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLD_PLAIN, str(tmp_path)], stdout=subprocess.PIPE, text=True
    )
    built = AssertionError("built before the lock")
    patches = {
        "ed": (ed, "create_train_state"),
        "gan": (gan, "ensure_ed_run"),
        "classifier": ("dpcgjax.data.build", "ensure_dataset"),
    }[module]
    main = {"ed": ed.main, "gan": gan.main, "classifier": classifier.main}[module]
    try:
        assert holder.stdout.readline().strip() == "locked"
        target = patches[0]
        patch = (
            mock.patch(f"{target}.{patches[1]}", side_effect=built)
            if isinstance(target, str)
            else mock.patch.object(target, patches[1], side_effect=built)
        )
        with patch:
            code, line = main_fails(main, ["--config", "tiny", "--workdir", str(tmp_path)])
    finally:
        holder.kill()
        holder.wait()
    assert code == 2 and f"in use by pid {holder.pid}" in line
