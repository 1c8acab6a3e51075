"""Zenoh's raw consensus round rate: the baseline the emulation's epoch rate is compared to.

n client processes and one router, each client a node of a graph (a line graph for degree 2; for
degree d every node linked to the d/2 nearest on each side). Each client does synchronous rounds
with no filter work: publish a consensus-sized payload (Omega 4x4 and q, 160 bytes plus a header)
to each neighbour on its link key, then wait until every neighbour's message of that round
has arrived. Messages are handled as the project's transport handles a node's hot subscription
in lockstep (zenoh pushes them into a FIFO channel that the main thread drains; see
common.transport.zenoh_transport), without the codec or any maths.

    python bench/bench_zenoh_raw.py --n 7 --degree 2 --rounds 2000

prints rounds/s (the slowest client's). Startup barrier: every client's liveliness token, then
a 'go' from the launcher, then a short settle (see DESIGN.md: messages right after joining can
be lost). Results travel back over Zenoh, never over stdout.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import queue
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from common.transport import wakeup  # noqa: E402
from common.transport.cli import StopFlag, ZenohOptions  # noqa: E402

PREFIX = "bench"
_HEADER = struct.Struct("<IH")  # round, sender
_PAD = bytes(160)  # 4x4 + 4 float64, the size of an information pair with s = 4
GO_TIMEOUT = 120.0  # a worker that sees no 'go' for this long exits


def neighbours(i: int, n: int, degree: int) -> list[int]:
    """Line graph (degree 2) or its power: every node within degree // 2 hops of i on the line."""
    h = max(1, degree // 2)
    return [j for j in range(max(0, i - h), min(n, i + h + 1)) if j != i]


# --- worker -----------------------------------------------------------------------------------
@contextlib.contextmanager
def _joined(i: int, nbrs: list[int], opts: ZenohOptions, settle: float):
    """A worker's session and zenoh entities (its links' FIFO channel, one publisher per
    neighbour, its liveliness token), past the launcher's go and the settle time: yields
    (session, inbox, publishers), or None when the launcher is gone or never got going.
    Everything is undeclared and the session closed on the way out."""
    import zenoh

    from common.transport.zenoh_transport import batch_sender_threads, open_session

    stop = StopFlag()
    session = open_session(opts)
    entities: list = []
    try:
        go = queue.SimpleQueue()
        links = session.declare_subscriber(f"{PREFIX}/link/*/{i}", zenoh.handlers.FifoChannel(4096))
        entities.append(links)
        entities.append(session.declare_subscriber(f"{PREFIX}/go", lambda s: go.put(1)))
        pubs = [session.declare_publisher(f"{PREFIX}/link/{i}/{j}",
                                          congestion_control=zenoh.CongestionControl.BLOCK) for j in nbrs]
        entities += pubs
        batch_sender_threads()  # as ZenohTransport does on a new publisher (a tx thread may start late)
        entities.append(session.liveliness().declare_token(f"{PREFIX}/alive/{i}"))
        go_deadline = time.monotonic() + GO_TIMEOUT
        going = False
        while not going:
            try:
                going = go.get(timeout=0.1) == 1
            except queue.Empty:
                if stop.is_set() or time.monotonic() > go_deadline:
                    break  # the launcher is gone or never got going: do not linger
        if not going:
            yield None
            return
        time.sleep(settle)
        yield session, links.handler, pubs
    finally:
        for e in entities:
            try:
                e.undeclare()
            except Exception:
                pass
        session.close()


def _report(session, i: int, rounds: int, elapsed: float, ok: bool = True) -> None:
    import zenoh

    result = {"id": i, "ok": ok, "rounds": rounds, "elapsed": elapsed, "pid": os.getpid()}
    session.put(f"{PREFIX}/result/{i}", json.dumps(result).encode(), congestion_control=zenoh.CongestionControl.BLOCK)
    time.sleep(0.2)  # let the result leave before the session closes


def worker(i: int, n: int, degree: int, rounds: int, warmup: int, opts: ZenohOptions, settle: float,
           round_timeout: float) -> int:  # noqa: ARG001 - the raw loop has no deadline (see below)
    nbrs = neighbours(i, n, degree)
    with _joined(i, nbrs, opts, settle) as joined:
        if joined is None:
            return 1
        session, inbox, pubs = joined
        received: dict[int, int] = {}
        need = len(nbrs)
        total = warmup + rounds
        t_start = time.perf_counter()
        for r in range(total):
            if r == warmup:
                t_start = time.perf_counter()
            payload = _HEADER.pack(r, i) + _PAD
            for p in pubs:
                p.put(payload)
            # zenoh's recv has no timeout: a worker stuck here is killed by the launcher
            while received.get(r, 0) < need:
                got = _HEADER.unpack_from(inbox.recv().payload.to_bytes())[0]
                received[got] = received.get(got, 0) + 1
            received.pop(r, None)
        _report(session, i, rounds, time.perf_counter() - t_start)
        return 0


def worker_lean(i: int, n: int, degree: int, rounds: int, warmup: int, opts: ZenohOptions, settle: float,
                round_timeout: float) -> int:  # noqa: ARG001 - no deadline, as the raw loop
    """The raw loop plus the codec's and the maths' work of a robot's round, written out in one
    function: each received message through ``codec.decode`` and a key check, the round's
    values through ``consensus.combine``, the next round's messages through ``codec.encode``.
    No ZenohTransport, no node logic: what a round costs with those layers gone (a ceiling)."""
    from common.maths import consensus
    from common.wire import codec
    from common.wire.messages import Consensus

    nbrs = neighbours(i, n, degree)
    with _joined(i, nbrs, opts, settle) as joined:
        if joined is None:
            return 1
        session, inbox, publishers = joined
        pubs = list(zip(nbrs, publishers))
        sender_of = {f"{PREFIX}/link/{j}/{i}": j for j in nbrs}
        w = 1.0 / (len(nbrs) + 1)  # equal weights on the closed neighbourhood
        terms = [(j, w) for j in sorted([i, *nbrs])]
        info = tuple(float(x) for x in range(20))  # a flat pair of s = 4
        layout = consensus.Layout((consensus.MATRIX, 4), (consensus.VECTOR, 4))
        early: dict[int, dict[int, tuple]] = {}
        need = len(nbrs)
        t_start = time.perf_counter()
        decode, encode, combine = codec.decode, codec.encode, consensus.combine
        for r in range(warmup + rounds):
            if r == warmup:
                t_start = time.perf_counter()
            for j, p in pubs:
                p.put(encode(Consensus(0, 0, r, i, j, 4, info, 0.0)))
            got = early.pop(r, {})
            while len(got) < need:
                sample = inbox.recv()
                key = str(sample.key_expr)
                m = decode(sample.payload.to_bytes())
                if type(m) is not Consensus or sender_of.get(key) != m.sender or m.receiver != i:
                    raise RuntimeError(f"worker {i}: unexpected message on {key}")
                (got if m.l == r else early.setdefault(m.l, {}))[m.sender] = m.value
            info = combine(i, terms, info, got, layout)
        _report(session, i, rounds, time.perf_counter() - t_start)
        return 0


def worker_transport(i: int, n: int, degree: int, rounds: int, warmup: int, opts: ZenohOptions, settle: float,
                     round_timeout: float) -> int:
    """The same rounds through the project's transport layer: ZenohTransport (decode and key
    checks in the callback, dispatch in poll) and codec-encoded Consensus messages; no maths."""
    import numpy as np

    from common.transport.zenoh_transport import ZenohTransport
    from common.wire.messages import Consensus

    stop = StopFlag()
    nbrs = neighbours(i, n, degree)
    received: dict[int, int] = {}
    go: list = []
    t = ZenohTransport(opts, name=f"bench-{i}", channel=True)  # as the shells run a lockstep node
    try:
        t.subscribe(f"{PREFIX}/link/*/{i}", lambda k, m: received.__setitem__(m.l, received.get(m.l, 0) + 1), hot=True)
        t.subscribe(f"{PREFIX}/go", lambda k, m: go.append(1))
        t.declare_liveliness(f"{PREFIX}/alive/{i}")
        go_deadline = time.monotonic() + GO_TIMEOUT
        while not go:
            t.poll(0.1)
            if stop.is_set() or time.monotonic() > go_deadline:
                return 1
        time.sleep(settle)
        info = tuple(np.eye(4).ravel().tolist()) + (0.0,) * 4  # the flat pair, as the robots send it
        keys = [f"{PREFIX}/link/{i}/{j}" for j in nbrs]
        ok = True
        t_start = time.perf_counter()
        for r in range(warmup + rounds):
            if r == warmup:
                t_start = time.perf_counter()
            for j, key in zip(nbrs, keys):
                t.publish(key, Consensus(0, 0, r, i, j, 4, info))
            deadline = time.monotonic() + round_timeout
            while received.get(r, 0) < len(nbrs):
                t.poll(0.1)
                if stop.is_set() or time.monotonic() > deadline:
                    ok = False
                    break
            if not ok:
                break
            received.pop(r, None)
        elapsed = time.perf_counter() - t_start
        result = {"id": i, "ok": ok, "rounds": rounds if ok else r - warmup, "elapsed": elapsed, "pid": os.getpid()}
        t.publish_raw(f"{PREFIX}/result/{i}", json.dumps(result).encode())
        time.sleep(0.2)
        return 0 if ok else 1
    finally:
        t.close()


# --- launcher ---------------------------------------------------------------------------------
def _kill(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
    deadline = time.monotonic() + 5
    for p in procs:
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def _sigterm_interrupts() -> None:
    """SIGTERM ends the launcher like Ctrl-C, so its finally still stops every child."""
    import threading

    def handler(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # once: the cleanup must not be interrupted
        raise KeyboardInterrupt

    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        signal.signal(signal.SIGTERM, handler)


def run_bench(n: int = 7, degree: int = 2, rounds: int = 2000, warmup: int = 100, port: int = 17447,
              settle: float = 0.5, timeout: float = 300.0, round_timeout: float = 10.0,
              quiet: bool = True, layer: str = "raw", pin_cpus: str = "auto", cpu_latency: str = "auto") -> dict:
    """Start a router and n clients, run the rounds, return {'rounds_per_s', ...}; kills everything.

    ``pin_cpus``: the processes are placed on CPUs as the cluster places its own
    (common.transport.placement: worker i where robot i goes), and ``cpu_latency`` is the
    cluster's wake-up latency request (common.transport.wakeup), so both rates are measured alike."""
    with wakeup.request(cpu_latency):
        return _run_bench(n, degree, rounds, warmup, port, settle, timeout, round_timeout, quiet, layer, pin_cpus)


def _run_bench(n: int, degree: int, rounds: int, warmup: int, port: int, settle: float, timeout: float,
               round_timeout: float, quiet: bool, layer: str, pin_cpus: str) -> dict:
    """:func:`run_bench` under its wake-up latency request."""
    import zenoh

    from common.transport import placement
    from common.transport.zenoh_transport import open_session

    cpus = placement.available_cpus()
    plan = placement.cpu_plan(n, cpus, pin_cpus)

    endpoint = f"tcp/127.0.0.1:{port}"
    out = subprocess.DEVNULL if quiet else None
    _sigterm_interrupts()
    procs: list[subprocess.Popen] = []
    pinned = False
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    try:
        procs.append(subprocess.Popen([sys.executable, "-m", "orchestration.router", "--listen", endpoint],
                                      cwd=ROOT, env=env, stdout=out, stderr=out, start_new_session=True))
        placement.pin(procs[-1].pid, plan.get("router"))
        for i in range(n):
            procs.append(subprocess.Popen(
                [sys.executable, str(Path(__file__).resolve()), "--worker", str(i), "--n", str(n),
                 "--degree", str(degree), "--rounds", str(rounds), "--warmup", str(warmup),
                 "--port", str(port), "--settle", str(settle), "--round-timeout", str(round_timeout),
                 "--layer", layer],
                cwd=ROOT, env=env, stdout=out, stderr=out, start_new_session=True))
            placement.pin(procs[-1].pid, plan.get(f"robot/{i}"))
        if plan:
            pinned = placement.pin_threads([plan["launcher"]])  # zenoh's threads too (see placement)
        opts = ZenohOptions(connect=(endpoint,), open_timeout=20.0)
        session = open_session(opts)
        alive: set[str] = set()
        results: queue.SimpleQueue = queue.SimpleQueue()
        ents = []
        try:
            events: queue.SimpleQueue = queue.SimpleQueue()
            ents.append(session.liveliness().declare_subscriber(
                f"{PREFIX}/alive/*", lambda s: events.put((str(s.key_expr), s.kind == zenoh.SampleKind.PUT)),
                history=True))
            ents.append(session.declare_subscriber(
                f"{PREFIX}/result/*", lambda s: results.put(json.loads(s.payload.to_bytes()))))
            deadline = time.monotonic() + 60
            while len(alive) < n:
                if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                    raise RuntimeError(f"startup barrier: {len(alive)}/{n} clients alive")
                try:
                    key, up = events.get(timeout=0.1)
                except queue.Empty:
                    continue
                (alive.add if up else alive.discard)(key)
            time.sleep(settle)
            from common.wire import codec
            from common.wire.messages import Control

            # a real Control message: the transport-layer workers decode it, raw workers ignore it
            session.put(f"{PREFIX}/go", codec.encode(Control("go")), congestion_control=zenoh.CongestionControl.BLOCK)
            got: list[dict] = []
            deadline = time.monotonic() + timeout
            while len(got) < n:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"timed out with {len(got)}/{n} results")
                try:
                    got.append(results.get(timeout=0.2))
                except queue.Empty:
                    if all(p.poll() is not None for p in procs[1:]):
                        # every worker is gone: a result may still be on its way through the router
                        try:
                            while len(got) < n:
                                got.append(results.get(timeout=2.0))
                        except queue.Empty:
                            pass
                        break
        finally:
            for e in ents:
                try:
                    e.undeclare()
                except Exception:
                    pass
            session.close()
        if len(got) < n or not all(r["ok"] for r in got):
            raise RuntimeError(f"raw bench failed: {got}")
        rates = sorted(r["rounds"] / r["elapsed"] for r in got)
        return {"n": n, "degree": degree, "rounds": rounds, "layer": layer, "rounds_per_s": rates[0],
                "rounds_per_s_median": rates[len(rates) // 2],
                "messages_per_s": rates[0] * sum(len(neighbours(i, n, degree)) for i in range(n))}
    finally:
        _kill(procs)
        if pinned:
            placement.pin_threads(cpus)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=7)
    ap.add_argument("--degree", type=int, default=2, help="2: line graph; d: d/2 nearest on each side")
    ap.add_argument("--rounds", type=int, default=2000)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--port", type=int, default=17447)
    ap.add_argument("--settle", type=float, default=0.5)
    ap.add_argument("--round-timeout", type=float, default=10.0)
    ap.add_argument("--layer", choices=["raw", "lean", "transport"], default="raw",
                    help="raw: zenoh publish/subscribe only (the baseline); lean: plus the codec's and the "
                         "combine's work of a robot's round, in one function; transport: through ZenohTransport "
                         "and the codec with Consensus messages, no maths")
    ap.add_argument("--pin-cpus", choices=["auto", "on", "off"], default="auto",
                    help="place the processes on CPUs as the cluster does (common.transport.placement)")
    ap.add_argument("--cpu-latency", choices=wakeup.MODES, default="auto",
                    help="the cluster's CPU wake-up latency request (common.transport.wakeup)")
    ap.add_argument("--json", action="store_true", help="print the result as one JSON line")
    ap.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker is not None:
        opts = ZenohOptions(connect=(f"tcp/127.0.0.1:{args.port}",), open_timeout=20.0)
        fn = {"raw": worker, "lean": worker_lean, "transport": worker_transport}[args.layer]
        return fn(args.worker, args.n, args.degree, args.rounds, args.warmup, opts, args.settle, args.round_timeout)
    res = run_bench(args.n, args.degree, args.rounds, args.warmup, args.port, args.settle,
                    round_timeout=args.round_timeout, layer=args.layer, pin_cpus=args.pin_cpus,
                    cpu_latency=args.cpu_latency)
    if args.json:
        print(json.dumps(res))
    else:
        print(f"zenoh {args.layer} consensus rounds: n={res['n']} degree={res['degree']}: "
              f"{res['rounds_per_s']:.0f} rounds/s (median client {res['rounds_per_s_median']:.0f}), "
              f"{res['messages_per_s']:.0f} messages/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
