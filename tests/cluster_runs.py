"""What the Zenoh cluster tests share: a run that fails the test with its nodes' logs, the node
processes a run left behind (there must be none), and the wait for a session to know of another
session's subscriber before it puts."""

from __future__ import annotations

import sqlite3
import subprocess
import time
from pathlib import Path

import pytest

#: what a node process's command line holds
NODE_PATTERNS = ("robot_agent", "base_station", "target_sim", "orchestration.router")


def last_epoch(db_path: Path) -> int:
    """The newest epoch a run's database holds (-1: none yet, or not there)."""
    try:
        with sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=0.2) as c:
            row = c.execute("SELECT max(k) FROM truth").fetchone()
        return -1 if row is None or row[0] is None else int(row[0])
    except sqlite3.Error:
        return -1


def leftover_nodes(tag: str) -> list[str]:
    """Command lines of node processes still running that belong to run folder ``tag``."""
    out = subprocess.run(["pgrep", "-af", tag], capture_output=True, text=True).stdout
    return [line for line in out.splitlines() if "pgrep" not in line and any(p in line for p in NODE_PATTERNS)]


def node_logs(out: Path) -> str:
    """The tail of every node's log of the run in ``out``."""
    return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}"
                     for p in sorted((out / "logs").glob("*.log")))


def run_or_fail(scenario, out: Path, on_epoch=None, **opts):
    """Run a local cluster into ``out`` (``on_epoch``: run_cluster's callback); a failed run fails
    the test with its nodes' logs, and no node process may be left when it returns."""
    from orchestration.cluster import ClusterOptions, run_cluster

    result = run_cluster(scenario, ClusterOptions(out=out, **opts), on_epoch=on_epoch)
    if not result.ok:
        pytest.fail("cluster run failed:\n" + "\n".join(result.failures) + "\n" + node_logs(out))
    assert leftover_nodes(str(out)) == [], node_logs(out)
    return result


def sees_remote_subscriber(session, key: str, timeout: float = 10.0) -> bool:
    """Whether the zenoh ``session`` learns, within ``timeout`` s, of a subscriber on ``key`` in
    another session: the matching status of a publisher that leaves local subscribers out. A put
    made before that may never leave the session (zenoh's write-side filtering), which a session
    just opened on a busy host can take a while to get past. Zenoh's routes are the session's,
    not the publisher's: a publisher declared on ``key`` later sends too."""
    import zenoh

    pub = session.declare_publisher(key, allowed_destination=zenoh.Locality.REMOTE)
    try:
        end = time.monotonic() + timeout
        while not pub.matching_status.matching:
            if time.monotonic() >= end:
                return False
            time.sleep(0.01)
        return True
    finally:
        pub.undeclare()
