import compileall
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def pytest_sessionstart(session):
    """Compile the project's modules to bytecode once, before any test starts a process. Where
    PYTHONDONTWRITEBYTECODE is set (it is on these machines) no import writes it, so each of the
    hundreds of node processes the suite starts compiled every module again: 12 % of the wall
    time of test_deaths.py's abort tests (28-32 s against 32-36 s, measured 2026-12-17). Nothing
    is written where the tree cannot be (quiet, as an import would be)."""
    for package in ("common", "robot_agent", "base_station", "target_sim", "orchestration"):
        compileall.compile_dir(ROOT / package, quiet=2)  # run_cluster.py, a script, is compiled anyway


@pytest.fixture
def rng():
    return np.random.default_rng(20201)


def random_spd(rng, s, scale=1.0):
    A = rng.normal(size=(s, s))
    return scale * (A @ A.T + s * np.eye(s) * 0.1)


def random_connected_graph(rng, n, p=0.4):
    from common.maths import graphs

    while True:
        adj = np.triu(rng.random((n, n)) < p, 1)
        adj = adj | adj.T
        if graphs.is_connected(adj):
            return adj


def bench_script(name: str):
    """``bench/<name>.py`` loaded as a module (the bench scripts are run by hand, not installed)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, ROOT / "bench" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
