"""benchmarks.child: a case's result comes back from its own process; a failed exit is named."""

import pytest

from benchmarks.child import run_in_child


def _square(x, queue):
    queue.put({"square": x * x})


def _put_then_fail(queue):
    queue.put({})
    raise SystemExit(3)


def test_a_case_runs_in_its_own_process_and_a_failure_is_named():
    assert run_in_child(_square, (7,), timeout_s=120, what="square") == {"square": 49}
    with pytest.raises(RuntimeError, match="case x exited with code 3"):
        run_in_child(_put_then_fail, (), timeout_s=120, what="case x")


def _crash(queue):
    raise SystemExit(5)


def _hang(queue):
    import time

    time.sleep(60)


def test_a_crash_is_noticed_at_once_and_a_hang_is_stopped_at_its_timeout():
    import time

    t = time.monotonic()
    with pytest.raises(RuntimeError, match="crash exited with code 5"):
        run_in_child(_crash, (), timeout_s=300, what="crash")
    assert time.monotonic() - t < 60  # not the 300 s timeout
    with pytest.raises(RuntimeError, match="hang ran past its 3 s and was stopped"):
        run_in_child(_hang, (), timeout_s=3, what="hang")
