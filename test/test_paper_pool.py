"""The one process pool of `vcav paper` (`paper/pool.py`) and the split of the runs into those
that need no tuning and those that wait for one (`paper/specs.runs_after_tuning`)."""
import math

import pytest

from virtual_cavity.paper.pool import TaskQueue
from virtual_cavity.paper.specs import build_specs, runs_after_tuning


def test_tasks_run_highest_priority_first_and_added_tasks_are_ranked_with_the_rest():
    order = []
    q = TaskQueue(1)
    q.add(1.0, abs, -1, order.append)
    q.add(2.0, abs, -2, order.append)

    def five(r):
        order.append(r)
        q.add(3.0, abs, -3, order.append)        # added after 5 ran: still ahead of 2 and 1
    q.add(5.0, abs, -5, five)
    q.add(math.inf, abs, -9, order.append)
    q.run()
    assert order == [9, 5, 3, 2, 1]
    assert len(q) == 0


def test_two_workers_run_every_task_and_those_the_callbacks_add():
    got = []
    q = TaskQueue(2)

    def first(r):
        got.append(r)
        for k in range(3):
            q.add(0.0, math.sqrt, float(k * k), got.append)
    q.add(10.0, math.sqrt, 16.0, first)
    for k in (25.0, 36.0):
        q.add(1.0, math.sqrt, k, got.append)
    q.run()
    assert sorted(got) == [0.0, 1.0, 2.0, 4.0, 5.0, 6.0]


@pytest.mark.parametrize('jobs', [1, 2])
def test_an_exception_of_a_task_is_raised_by_run(jobs):
    q = TaskQueue(jobs)
    q.add(1.0, math.sqrt, -1.0, lambda r: None)
    with pytest.raises(ValueError):
        q.run()


def test_the_runs_that_wait_for_a_tuning_are_the_tuned_adrc_and_the_matched_rf_adrc():
    seeds = (1, 2)
    first = build_specs(0.05, None, None, 'inprocess', seeds, None)
    full = build_specs(0.05, (300.0, 200.0), (200.0, 2000.0), 'inprocess', seeds, 1941.0)
    later = runs_after_tuning(full, first)
    assert len(first) + len(later) == len(full)
    assert {s.key for s in first} <= {s.key for s in full}
    # the tuned ADRC on every seed with and without the delay, their twins, the matched fillings
    assert sorted(s.key for s in later) == sorted(
        [f's3_best_seed{k}' for k in seeds] + [f's3_best_nd_seed{k}' for k in seeds]
        + ['s3_best_q', 's3_best_nd_q', 'fill_s2_xo', 'start_s2_xo'])
    # the specs that need no tuning are the same with or without it
    same = {s.key: s for s in full}
    assert all(same[s.key] == s for s in first)
