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
