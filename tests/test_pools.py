"""Where jobs run (ultradp.pools): a worker that dies is replaced and its jobs run again."""

import logging
from concurrent.futures.process import BrokenProcessPool

import pytest
from pool_jobs import die, die_once

from ultradp.pools import POOL_RESTARTS, finished


def test_a_worker_that_dies_is_replaced_and_the_jobs_in_flight_run_again(tmp_path, caplog):
    jobs = [(str(tmp_path / "died"), value) for value in range(6)]
    with caplog.at_level(logging.WARNING, logger="ultradp.pools"):
        order = [(job[1], future.result()) for job, future in finished(die_once, [jobs[:3], jobs[3:]], workers=2)]
    assert (tmp_path / "died").exists()  # job 2's first worker died
    assert sorted(order) == [(value, 10 * value) for value in range(6)]  # each job once, with its result
    assert {v for v, _ in order[:3]} == {0, 1, 2}  # the first phase ended before the second began
    assert f"a worker died (restart 1 of {POOL_RESTARTS})" in caplog.text


def test_workers_that_keep_dying_end_it():
    with pytest.raises(BrokenProcessPool, match=f"workers died {POOL_RESTARTS + 1} times; 1 job"):
        list(finished(die, [[1]], workers=1))
