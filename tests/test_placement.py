"""Placement of a local cluster's processes on CPUs (common.transport.placement)."""

import os
import threading

import pytest

from common.transport import placement


@pytest.mark.parametrize("n", [1, 2, 5, 7, 20, 50])
@pytest.mark.parametrize("ncpu", [2, 3, 4, 8])
def test_robots_in_contiguous_blocks_one_per_cpu(n, ncpu):
    cpus = list(range(10, 10 + ncpu))  # any CPU numbers, not only 0..k
    plan = placement.cpu_plan(n, cpus, "on")
    robots = [plan[f"robot/{i}"] for i in range(n)]
    assert robots == sorted(robots)  # contiguous label blocks, in CPU order
    used = sorted(set(robots))
    assert used == cpus[:min(n, ncpu)]  # as many blocks as CPUs (or robots)
    sizes = [robots.count(c) for c in used]
    assert max(sizes) - min(sizes) <= 1 and sizes == sorted(sizes, reverse=True)  # balanced, extras first
    assert plan["router"] == plan["launcher"] == cpus[-1]
    assert plan["target/0"] == plan["base/0"] == cpus[0]
    assert set(plan) == {f"robot/{i}" for i in range(n)} | {"router", "launcher", "target/0", "base/0"}


def test_line_graph_neighbours_mostly_share_a_cpu():
    plan = placement.cpu_plan(7, [0, 1], "on")
    split = [i for i in range(6) if plan[f"robot/{i}"] != plan[f"robot/{i + 1}"]]
    assert split == [3]  # one of the six links crosses CPUs


def test_auto_pins_only_an_oversubscribed_machine_and_off_never():
    assert placement.cpu_plan(7, [0, 1], "auto")  # 11 processes on 2 CPUs
    assert placement.cpu_plan(7, list(range(10)), "auto")  # 11 on 10
    assert placement.cpu_plan(7, list(range(11)), "auto") == {}  # one CPU each: the kernel does fine
    assert placement.cpu_plan(7, [0, 1], "off") == {}
    assert placement.cpu_plan(7, [3], "on") == {}  # one CPU: nothing to place
    assert placement.cpu_plan(3, [1, 1, 0], "on")["router"] == 1  # duplicates and order do not matter


def test_bad_mode_and_team_size_are_refused():
    with pytest.raises(ValueError, match="pinning mode 'sometimes'"):
        placement.cpu_plan(5, [0, 1], "sometimes")
    with pytest.raises(ValueError, match="n = 0"):
        placement.cpu_plan(0, [0, 1], "on")


def test_pin_sets_the_calling_threads_affinity_and_pin_to_restores_it():
    cpus = placement.available_cpus()
    seen = {}

    def body():  # a thread of its own, so the test process keeps its CPUs
        seen["pinned"] = placement.pin(0, cpus[-1])
        seen["during"] = os.sched_getaffinity(0)
        seen["restored"] = placement.pin_to(0, cpus)
        seen["after"] = os.sched_getaffinity(0)

    t = threading.Thread(target=body)
    t.start()
    t.join()
    assert seen == {"pinned": True, "during": {cpus[-1]}, "restored": True, "after": set(cpus)}
    assert placement.pin(0, None) is False
    assert placement.pin_to(0, [10 ** 6]) is False  # a CPU that does not exist: refused, no raise
