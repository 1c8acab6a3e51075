import compileall
import contextlib
import os
import socket
import subprocess
import threading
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


@contextlib.contextmanager
def small_tmpfs(path: Path, size: str):
    """A real small file system mounted at ``path`` (made here) for the test's full disk (root
    only: skipped elsewhere, or where mount is refused), unmounted at the end."""
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    path.mkdir(parents=True, exist_ok=True)
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.decode().strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


@contextlib.contextmanager
def silent_listener():
    """A TCP port on loopback that accepts connections and never says a word (another program's
    port): yields (port, the connections accepted so far); all closed at the end."""
    server = socket.create_server(("127.0.0.1", 0))
    accepted: list[socket.socket] = []
    stop = threading.Event()

    def serve() -> None:
        server.settimeout(0.1)
        while not stop.is_set():
            try:
                accepted.append(server.accept()[0])
            except OSError:
                continue

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield server.getsockname()[1], accepted
    finally:
        stop.set()
        thread.join(2)
        for c in accepted:
            c.close()
        server.close()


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
