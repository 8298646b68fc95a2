"""A synthetic build stopped, misdirected or fed bad parameters: one line, nothing left behind."""

import os
import pathlib
import signal
import subprocess
import sys
import time
from unittest import mock

import pytest

from dpcgjax.data import build as B

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
ONE = {"per_category": 3, "categories": ("chair",), "progress": False}


def test_a_script_build_of_the_wide_variety_asks_its_child_for_it(tmp_path):
    calls = []

    class Child:
        def __init__(self, cmd, env):
            calls.append(cmd)

        def wait(self):
            return 0

    with (
        mock.patch.object(B, "_spawn_is_safe", return_value=False),
        mock.patch.object(B.subprocess, "Popen", Child),
    ):
        B.build(tmp_path / "w", workers=2, variety="wide", **ONE)
    cmd = calls[0]
    assert cmd[cmd.index("--variety") + 1] == "wide"


def test_an_output_that_is_a_file_is_one_line(tmp_path):
    f = tmp_path / "f"
    f.write_text("x")
    with pytest.raises(ValueError, match="is a file") as e:
        B.build(f, workers=1, **ONE)
    assert "\n" not in str(e.value) and f.read_text() == "x"


def test_a_negative_seed_is_refused_before_anything_is_written(tmp_path):
    with pytest.raises(ValueError, match="seed must be a whole number >= 0"):
        B.build(tmp_path / "d", seed=-1, workers=1, **ONE)
    assert not (tmp_path / "d" / B.MANIFEST).exists()
    B._check_manifest(tmp_path / "d", B._manifest(3, 0, ("chair",)))  # a valid build may follow


def test_a_rerun_removes_what_a_killed_build_left_in_the_cache(tmp_path):
    root = B.build(tmp_path / "d", workers=1, **ONE)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    left = [root / "cache" / f"train.npz.{k}-{dead.pid}" for k in ("tmp", "complete")]
    live = root / "cache" / f"val.npz.partial_points-{os.getppid()}"  # a concurrent build's
    for p in (*left, live):
        p.write_bytes(b"\0" * 1024)
    B.build(root, workers=1, **ONE)
    assert not any(p.exists() for p in left) and live.exists()


def _children(pid):
    found = []
    for stat in pathlib.Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def _alive(pid):
    try:
        state = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _cmdline(pid):
    try:
        return pathlib.Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
    except OSError:
        return ""


def _started(root):
    tmp = root / ".tmp"
    return tmp.is_dir() and any(tmp.iterdir())


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_a_stopped_build_prints_one_line_and_its_workers_stop(tmp_path, sig):
    root = tmp_path / "d"
    cmd = [sys.executable, "-m", "dpcgjax.data", "build", "--out", str(root), "--quiet"]
    cmd += ["--per-category", "40", "--categories", "chair,table,car,lamp", "--workers", "2"]
    env = dict(os.environ, PYTHONPATH=REPO)
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 120
        while not _started(root) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
        assert _started(root), "the workers never began"
        workers = [w for w in _children(proc.pid) if "spawn_main" in _cmdline(w)]
        assert workers
        proc.send_signal(sig)
        proc.wait(timeout=60)
        time.sleep(3)  # an orphaned worker would go on writing and print a broken pipe
        assert not [w for w in workers if _alive(w)]
        snapshot = sorted(str(p) for p in root.rglob("*"))
        time.sleep(2)
        assert sorted(str(p) for p in root.rglob("*")) == snapshot
    finally:
        proc.kill()
        err = proc.stderr.read()
    assert "Traceback" not in err
    if sig == signal.SIGTERM:
        assert proc.returncode == 128 + signal.SIGTERM
        assert [line for line in err.splitlines() if line.strip()] == [
            "python -m dpcgjax.data: interrupted; the finished models are kept: re-run the same "
            "command to resume"
        ]
