"""The numerical core and the node logic import no middleware (nor the signing library, nor Dask);
robots never import cvxpy. The study imports Dask only when given a scheduler."""

import subprocess
import sys

CORE = ["common.maths.kalman", "common.maths.consensus", "common.maths.graphs", "common.maths.dynamics",
        "common.maths.sensing", "common.maths.centralized", "common.maths.metrics", "common.scenario.config",
        "common.transport.base", "orchestration.engine", "robot_agent.node", "target_sim.node", "base_station.node",
        "base_station.strategies", "common.wire.signing"]


def imported_after(modules):
    code = ("import sys\n" + "".join(f"import {m}\n" for m in modules)
            + "print(' '.join(sorted(m for m in sys.modules "
            "if m.split('.')[0] in ('zenoh', 'msgpack', 'cvxpy', 'cryptography', 'dask', 'distributed'))))")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()


def test_core_imports_neither_zenoh_nor_msgpack():
    assert imported_after(CORE) == []


def test_robot_logic_never_imports_cvxpy():
    assert not [m for m in imported_after(["robot_agent.node", "target_sim.node"]) if m.startswith("cvxpy")]


def test_the_study_imports_dask_only_for_a_scheduler():
    assert imported_after(["orchestration.study", "orchestration.study_runs"]) == []
