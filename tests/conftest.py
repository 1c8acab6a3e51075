import numpy as np
import pytest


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
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parents[1] / "bench" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
