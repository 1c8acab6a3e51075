"""Fault injection: what can go wrong in a run, applied to a running cluster (issue 7).

    python -m orchestration.faults --run runs/x kill robot 3       # against a running cluster
    python -m orchestration.faults --run runs/x status             # its process table
    python run_cluster.py --fault "at=5s kill robot 3" --fault "at=12s restart robot 3"

A fault is one line, ``[at=WHEN] ACTION ARGS``; WHEN is seconds after 'go' (``5s``, ``2.5s``) or
an epoch (``40``), never negative, and only in a schedule given at launch (``run_cluster.py
--fault``, ``--faults-file``): this command line applies a fault when it is sent, so it refuses
``at=``. Numbers are written in ASCII digits (no ``nan``, ``inf`` or ``1_0``). Actions:

===============================  ==============================================================
``kill robot I|base|target``     SIGKILL the node's process group
``stop robot I|base``            SIGSTOP (a frozen node: its liveliness lasts until the lease ends)
``cont robot I|base``            SIGCONT
``restart robot I|base|target``  SIGKILL if running, then start it again (a robot with
                                 ``--rejoin``, the base station with ``--recover``, the target
                                 with ``--resume-after`` the last epoch whose truth
                                 the launcher saw)
``drop I-J`` / ``restore I-J``   lose every consensus message on the link between I and J / undo
``delay I-J MS``                 hold every consensus message on that link MS milliseconds
``partition 0,1,2/3,4``          drop every link between the groups; ``heal`` restores every link
``deteriorate I [SCALE]``        the target adds M Mᵀ to R_I now
``garbage``                      malformed payloads on every node key (``orchestration.garbage``), each
                                 put with the credentials of the key's owner
``fuzz COUNT``                   COUNT random or mutated payloads on every key (``orchestration.fuzz``),
                                 put the same way
``rogue I``                      robot I's credentials try a forged plan, another robot's
                                 heartbeat, a measurement and a 'stop'; then a session without
                                 credentials tries to join
===============================  ==============================================================

The launcher (``orchestration.cluster``) owns the processes, so it applies every fault, from its
schedule or from a request of this command line (a :class:`Control` on ``{p}/faultreq``, sent
with the ``operator`` credentials named in ``<run>/cluster.json``, and repeated under its id
every ``REQUEST_AGAIN`` s until the answer on ``{p}/faultlog`` comes: the launcher applies an id
once and answers each repeat). Link faults travel as
``Control('link')`` on ``{p}/fault/link`` to the robots' link emulators. The
:class:`FaultMonitor` (sans I/O, in the launcher) times what follows each fault: when the base
station reported a lost robot, when the repaired plan was held by every survivor.

Exit codes of this command line: 0 the launcher applied the fault (its answer printed); 1 no
answer from the router or the launcher (it may have been applied: asking again applies it
again); 2 bad input (a line that does not parse, ``at=``, no running cluster there), on one
line; 3 the launcher answered that it did not apply it (``"ok": false``, with the reason).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.transport.base import Outgoing
from common.wire.keys import Keys
from common.wire.messages import Control, EventReport, Heartbeat, Plan, Truth
from orchestration.processes import launcher_alive, process_state

ACTIONS = ("kill", "stop", "cont", "restart", "drop", "restore", "delay", "partition", "heal", "deteriorate",
           "garbage", "fuzz", "rogue")
_NODE_ACTIONS = ("kill", "stop", "cont", "restart")


#: the most payloads one ``fuzz`` fault makes (COUNT x the team's keys): they are made at once, in
#: the launcher's loop, and held until put (about 300 bytes each; fuzz 1000000 at n = 6 would take
#: some 16 GB and several minutes)
FUZZ_MAX_PAYLOADS = 1_000_000


#: the repair statuses that take a robot out of the plan: its token gone, or (realtime) its
#: heartbeats stopped while its token stayed (base_station.node.SILENT_AFTER)
OUT_OF_PLAN = ("robot_lost", "robot_silent")


class FaultError(ValueError):
    """A fault line that does not parse, or a schedule's fault that can never fire (``fault``:
    that one, so that a launcher can name the line it came from)."""

    def __init__(self, message: str, fault: Fault | None = None):
        super().__init__(message)
        self.fault = fault


@dataclass(frozen=True)
class Fault:
    action: str
    args: tuple[str, ...] = ()
    at_s: float | None = None  # seconds after 'go'
    at_epoch: int | None = None
    text: str = ""

    @property
    def node(self) -> str | None:
        """``robot/3``, ``base/0``, ``target/0`` for node actions."""
        if self.action not in _NODE_ACTIONS:
            return None
        return f"robot/{self.args[1]}" if self.args[0] == "robot" else f"{self.args[0]}/0"

    @property
    def robot(self) -> int:
        if self.action in _NODE_ACTIONS and self.args[0] == "robot":
            return int(self.args[1])
        if self.action in ("deteriorate", "rogue"):
            return int(self.args[0])
        return -1


#: an integer of the fault language: ASCII digits only (``str.isdigit`` takes '²', ``int`` takes
#: '٣' and '1_0')
_INT = r"[0-9]+"
#: a number of the fault language: ASCII decimal, optionally signed and with an exponent (``float``
#: takes 'nan', 'inf', '1_0' and non-ASCII digits)
_NUMBER = r"[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?"


def _is_int(s: str) -> bool:
    return re.fullmatch(_INT, s) is not None


def _number(s: str) -> float | None:
    """``s`` as a finite float when it is a plain decimal number, else None."""
    if re.fullmatch(_NUMBER, s) is None:
        return None
    x = float(s)
    return x if math.isfinite(x) else None  # '1e999' is inf


def _pair(text: str, line: str | None = None) -> tuple[int, int]:
    """``I-J`` -> (min, max); ``line``: the fault line it came from, named in the error."""
    m = re.fullmatch(rf"({_INT})-({_INT})", text)
    if not m or m.group(1) == m.group(2):
        raise FaultError(f"{f'{line!r}: ' if line is not None else ''}link {text!r}: expected I-J with I != J")
    i, j = int(m.group(1)), int(m.group(2))
    return min(i, j), max(i, j)


def parse(text: str, n: int | None = None) -> Fault:
    """One fault line -> :class:`Fault` (raises :class:`FaultError` saying what is wrong)."""
    words = text.split()
    at_s = at_epoch = None
    if words and words[0].startswith("at="):
        when = words.pop(0)[3:]
        if when.endswith("s"):
            at_s = _number(when[:-1])
            ok = at_s is not None and at_s >= 0
        else:
            at_epoch = int(when) if _is_int(when) else None
            ok = at_epoch is not None
        if not ok:  # -5 would fire at once, nan and inf never; 1_0 and '٣' are not written as numbers
            raise FaultError(f"{text!r}: 'at=' takes seconds >= 0 after 'go' (5s) or an epoch >= 0 (40), "
                             f"got {when!r}")
    if not words or words[0] not in ACTIONS:
        hint = ""
        if words and words[0].lower().startswith("at="):
            hint = f" (a time is written in lower case: 'at={words[0][3:]}')"
        elif words and words[0].lower().startswith("at"):
            hint = " (a time is written 'at=5s' or 'at=40', first)"
        raise FaultError(f"{text!r}: expected one of {', '.join(ACTIONS)}{hint}")
    action, args = words[0], tuple(words[1:])

    def robot_ok(s: str) -> None:
        if not _is_int(s) or (n is not None and int(s) >= n):
            raise FaultError(f"{text!r}: robot {s!r} is not a label in [0, {'n-1' if n is None else n - 1}]")

    if action in _NODE_ACTIONS:
        if not args or args[0] not in ("robot", "base", "target") or (args[0] == "robot") != (len(args) == 2) \
                or len(args) > 2:
            raise FaultError(f"{text!r}: expected '{action} robot I', '{action} base' or '{action} target'")
        if args[0] == "robot":
            robot_ok(args[1])
        if args[0] == "target" and action not in ("kill", "restart"):
            raise FaultError(f"{text!r}: the target can only be killed or restarted")
    elif action in ("drop", "restore"):
        if len(args) != 1:
            raise FaultError(f"{text!r}: expected '{action} I-J'")
        for i in _pair(args[0], text):
            robot_ok(str(i))
    elif action == "delay":
        if len(args) != 2:
            raise FaultError(f"{text!r}: expected 'delay I-J MS'")
        for i in _pair(args[0], text):
            robot_ok(str(i))
        ms = _number(args[1])
        if ms is None or ms < 0:  # nan and inf too: every node would drop the message as malformed
            raise FaultError(f"{text!r}: delay must be a finite number of milliseconds >= 0, got {args[1]!r}")
    elif action == "partition":
        groups = args[0].split("/") if len(args) == 1 else []
        if len(groups) < 2 or not all(re.fullmatch(rf"{_INT}(,{_INT})*", g) for g in groups):
            raise FaultError(f"{text!r}: expected 'partition 0,1/2,3,4'")
        labels = [v for g in groups for v in g.split(",")]
        for v in labels:
            robot_ok(v)
        if len({int(v) for v in labels}) != len(labels):
            raise FaultError(f"{text!r}: a robot in two groups (or twice in one)")
    elif action in ("heal", "garbage"):
        if args:
            raise FaultError(f"{text!r}: '{action}' takes no arguments")
    elif action == "deteriorate":
        if not 1 <= len(args) <= 2:
            raise FaultError(f"{text!r}: expected 'deteriorate I [SCALE]'")
        robot_ok(args[0])
        if len(args) == 2:
            scale = _number(args[1])
            if scale is None or scale <= 0:  # nan and inf too: the target would drop the message
                raise FaultError(f"{text!r}: scale must be a finite number > 0, got {args[1]!r}")
    elif action == "fuzz":
        if len(args) != 1:
            raise FaultError(f"{text!r}: expected 'fuzz COUNT'")
        if not _is_int(args[0]):
            raise FaultError(f"{text!r}: COUNT must be a whole number >= 0 in digits 0-9, got {args[0]!r}")
        keys = n * n + 2 * n + 5 if n is not None else 1  # len(fuzz.templates): every key of a team of n
        # by its digits first: int() refuses more than 4300 of them with its own ValueError
        if len(args[0].lstrip("0")) > len(str(FUZZ_MAX_PAYLOADS)) or int(args[0]) * keys > FUZZ_MAX_PAYLOADS:
            # every payload is made at once and held in the launcher until put (about 300 bytes each)
            raise FaultError(f"{text!r}: COUNT {args[0]} on each of the {keys} keys is more than "
                             f"{FUZZ_MAX_PAYLOADS:,} payloads; give at most {FUZZ_MAX_PAYLOADS // keys}")
    elif action == "rogue":
        if len(args) != 1:
            raise FaultError(f"{text!r}: expected 'rogue I'")
        robot_ok(args[0])
    return Fault(action, args, at_s, at_epoch, text.strip())


def check_schedule(schedule: list[Fault], T: int) -> None:
    """:class:`FaultError` for the first fault of a launcher's schedule that can never fire: one at
    an epoch at or beyond ``T`` (the run's epochs are 0 to T-1), or one at an epoch after an
    epoch-timed ``kill target`` with no ``restart target`` before it (the epochs stop while the
    target is dead, so an epoch-timed restart of it never comes either). A time in seconds fires
    whatever the epochs do, so a schedule with a ``restart target`` in seconds is not judged on
    the second count, and a fault in seconds is not judged against T (what did not fire by the
    run's end is reported then)."""
    for f in schedule:
        if f.at_epoch is not None and f.at_epoch >= T:
            raise FaultError(f"{f.text!r}: epoch {f.at_epoch} is never reached: the run's epochs are 0 to {T - 1} "
                             f"(time.T = {T})", f)
    if any(f.action == "restart" and f.node == "target/0" and f.at_epoch is None for f in schedule):
        return
    killed = None  # the epoch-timed 'kill target' the epochs stopped at, with no restart since
    # in epoch order, listing order within an epoch: the order the launcher applies them in
    for f in sorted((f for f in schedule if f.at_epoch is not None), key=lambda f: f.at_epoch):
        if killed is not None and f.at_epoch > killed.at_epoch:
            raise FaultError(f"{f.text!r}: epoch {f.at_epoch} is never reached: {killed.text!r} stops the epochs "
                             "(there are none while the target is dead) and no 'restart target' comes before it; "
                             "give it a time in seconds after 'go' instead "
                             f"('at=<N>s {' '.join(f.text.split()[1:])}'), which fires whatever the epochs do", f)
        if f.node == "target/0":
            killed = f if f.action == "kill" else None


def check_lockstep_delay(fault: Fault, scenario, links: dict | None = None) -> None:
    """:class:`FaultError` for a ``delay`` fault that, in lockstep, holds its link's values (the
    fault's MS on top of the link's own delay + jitter: the scenario's, or ``links[(i, j)]``, a
    ``--link``) for ``run.lockstep_timeout`` or longer: every such value would miss its round,
    as for ``--delay-ms`` or ``--link`` (``orchestration.preflight.check_lockstep_delays``)."""
    if fault.action != "delay" or scenario.run.mode != "lockstep":
        return
    link = (links or {}).get(_pair(fault.args[0]), scenario.link)
    why = held_past_lockstep(float(fault.args[1]) + link.delay_ms + link.jitter_ms, scenario.run.lockstep_timeout)
    if why:
        raise FaultError(f"{fault.text!r}: {why}", fault)


def held_past_lockstep(ms: float, timeout_s: float) -> str:
    """Why a link that holds its values up to ``ms`` cannot run in lockstep under a
    ``run.lockstep_timeout`` of ``timeout_s`` ('' when it can): a delay fault's, ``--delay-ms``'s
    and ``--link``'s refusals (``orchestration.preflight.check_lockstep_delays``) say it alike."""
    if ms < 1e3 * timeout_s:
        return ""
    return (f"holds values up to {ms:g} ms, as long as run.lockstep_timeout ({timeout_s:g} s) or longer: in "
            "lockstep every such value would miss its round and its sender would not be waited for again; give "
            "less delay, or a longer run.lockstep_timeout")


def link_control(fault: Fault, n: int) -> Control:
    """The ``Control('link')`` a link fault sends to the robots' link emulators."""
    if fault.action in ("drop", "restore", "delay"):
        pairs = [list(_pair(fault.args[0]))]
    elif fault.action == "partition":
        groups = [[int(v) for v in g.split(",")] for g in fault.args[0].split("/")]
        pairs = [[min(a, b), max(a, b)] for gi, g in enumerate(groups) for h in groups[gi + 1:] for a in g for b in h]
    else:  # heal
        pairs = [[i, j] for i in range(n) for j in range(i + 1, n)]
    mode = {"drop": "drop", "partition": "drop", "restore": "restore", "heal": "restore",
            "delay": "delay"}[fault.action]
    delay = float(fault.args[1]) if fault.action == "delay" else 0.0
    return Control("link", args={"mode": mode, "pairs": pairs, "delay_ms": delay})


# --- what follows a fault --------------------------------------------------------------------------
#: a death is noticed by the launcher's waitpid or the token's vanishing, and the base station's
#: report may come before either: reports up to this many seconds before the notice still count
_REPORT_BEFORE_NOTICE = 1.0

@dataclass
class FaultRecord:
    fault: str
    action: str
    robot: int
    t: float  # monotonic time applied
    epoch: int  # last epoch whose truth the launcher had seen
    detected_s: float | None = None  # base station's report of the lost robot, after the fault
    plan_ver: int | None = None  # the repair plan's version
    plan_s: float | None = None  # repair plan published
    active_s: float | None = None  # every survivor's heartbeat names the repair plan (or a later one)
    activate_at: int | None = None
    result: dict = field(default_factory=dict)  # anything the injector measured (rogue: refused, ...)

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items()}


class FaultMonitor:
    """Sans-I/O: timestamps what the team does after each fault (on the launcher's transport)."""

    def __init__(self, keys: Keys, n: int, T: int | None = None, verifier=None):
        self.keys = keys
        self.verifier = verifier  # Plan -> bool (common.wire.signing): a forged plan times nothing
        self.n = n
        self.T = T
        self.records: list[FaultRecord] = []
        self.epoch = -1
        self.plans: dict[int, tuple[float, Plan]] = {}
        self.plan_ver_of: dict[int, int] = {}  # robot -> latest plan_ver in its heartbeat
        self.out: set[int] = set()  # robots the base station took out
        self.foreign_plans = 0  # plans seen with a version no base station issued (forged)
        self._repairs: list[tuple[float, EventReport]] = []  # the latest repair reports, with arrival times

    def subscriptions(self) -> list[str]:
        return [self.keys.truth, self.keys.all_heartbeats, self.keys.event, self.keys.plan]

    def applied(self, fault: Fault, now: float, result: dict | None = None, robot: int | None = None,
                epoch: int | None = None) -> FaultRecord:
        """Record a fault applied at ``now`` and ``epoch`` (default: the newest epoch seen; a death:
        when it was first noticed, which may be after the base station's report of it arrived;
        that report is matched here)."""
        rec = FaultRecord(fault.text, fault.action, fault.robot if robot is None else robot, now,
                          self.epoch if epoch is None else epoch, result=dict(result or {}))
        self.records.append(rec)
        for t, report in self._repairs:
            if t >= now - _REPORT_BEFORE_NOTICE and self._match(rec, report, t):
                break
        return rec

    def _match(self, rec: FaultRecord, msg: EventReport, now: float) -> bool:
        """Time ``rec`` on the base station's repair report ``msg`` if it is the one that follows it."""
        wanted = ("kill", "stop", "died") if msg.status.startswith(OUT_OF_PLAN) else ("restart", "cont")
        if rec.robot != msg.robot or rec.action not in wanted or rec.detected_s is not None:
            return False
        rec.detected_s = max(0.0, now - rec.t)
        rec.plan_ver = msg.plan_ver
        rec.plan_s = rec.detected_s
        plan = self.plans.get(msg.plan_ver)
        rec.activate_at = plan[1].activate_at if plan else None
        return True

    def on_message(self, key: str, msg: Any, now: float) -> Outgoing:
        if isinstance(msg, Truth):
            if self.T is None or msg.k < self.T:  # a fuzzed truth must not move the clock
                self.epoch = max(self.epoch, msg.k)
        elif isinstance(msg, Plan):
            if self.verifier is None or self.verifier(msg):
                self.plans.setdefault(msg.ver, (now, msg))
        elif isinstance(msg, EventReport) and msg.strategy == "repair":
            if msg.status.startswith(OUT_OF_PLAN):
                self.out.add(msg.robot)
            elif msg.status.startswith("robot_rejoined"):
                self.out.discard(msg.robot)
            self._repairs.append((now, msg))
            del self._repairs[:-64]
            for rec in reversed(self.records):  # the latest fault on that robot
                if now >= rec.t and self._match(rec, msg, now):
                    break
        elif isinstance(msg, Heartbeat):
            self.plan_ver_of[msg.robot] = max(self.plan_ver_of.get(msg.robot, -1), msg.plan_ver)
            for rec in self.records:
                if rec.plan_ver is not None and rec.active_s is None:
                    survivors = [i for i in range(self.n) if i not in self.out]
                    if all(self.plan_ver_of.get(i, -1) >= rec.plan_ver for i in survivors):
                        rec.active_s = now - rec.t
        return []

    def on_tick(self, now: float) -> Outgoing:
        return []


# --- the command line ----------------------------------------------------------------------------
def state_path(run: Path) -> Path:
    return Path(run) / "cluster.json"


#: seconds between the command line's repeats of a request that has no answer yet
REQUEST_AGAIN = 0.5


def read_state(run: Path) -> dict:
    return json.loads(state_path(run).read_text())


#: what the command line reads of a ``cluster.json``: field -> (what it must be, the check)
_STATE_FIELDS = {
    "n": ("an integer", lambda v: isinstance(v, int) and not isinstance(v, bool)),
    "prefix": ("a string", lambda v: isinstance(v, str)),
    "endpoints": ("a list of strings", lambda v: isinstance(v, list) and all(isinstance(e, str) for e in v)),
    "processes": ("an object", lambda v: isinstance(v, dict) and all(isinstance(p, dict) for p in v.values())),
}


def state_problem(state: Any, fields: tuple[str, ...] = tuple(_STATE_FIELDS)) -> str | None:
    """What is wrong with a ``cluster.json``'s content for the command line (a field missing or of
    the wrong kind), else None."""
    if not isinstance(state, dict):
        return f"its cluster.json holds {type(state).__name__}, not an object (the launcher writes one)"
    missing = [f for f in fields if f not in state]
    if missing:
        return f"its cluster.json has no {', '.join(repr(f) for f in missing)} (the launcher writes them)"
    for f in fields:
        kind, ok = _STATE_FIELDS[f]
        if not ok(state[f]):
            return f"its cluster.json's {f!r} is not {kind}: {state[f]!r:.60}"
    return None


def not_running(state: dict) -> str | None:
    """Why the cluster a run folder's ``cluster.json`` describes is not running, else None. The
    file stays after the run; what goes is the launcher's process and the operator's credentials
    (``<run>/zenoh/``, removed when the run ends unless kept)."""
    if launcher_alive(state) is False:  # exited, or its pid now another process's
        return f"its launcher (pid {state.get('launcher_pid')}) has exited: the run has ended"
    config = state.get("operator_config")
    if config and not Path(config).exists():
        return f"the operator's credentials ({config}) are gone: the run has ended"
    return None


#: the command line's exit code for a request the launcher answered and did not apply ("ok": false);
#: 1 is for no answer (it may have been applied), 2 for bad input
EXIT_REFUSED = 3


def main(argv: list[str] | None = None) -> int:
    from common.transport.cli import OneLineParser, say

    p = OneLineParser(prog="python -m orchestration.faults", description=__doc__,
                      formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True, help="the run folder of a running cluster (holds cluster.json)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the launcher's answer (> 0)")
    p.add_argument("fault", nargs="+", help="a fault line without 'at=' (it is applied when sent), "
                                            "e.g. 'kill robot 3', or 'status'")
    args = p.parse_args(argv)
    if not (math.isfinite(args.timeout) and args.timeout > 0):
        p.error(f"--timeout: must be a finite number of seconds > 0, got {args.timeout!r}")
    text = " ".join(args.fault)
    try:
        state = read_state(Path(args.run))
    except (OSError, ValueError) as exc:
        why = ("no cluster.json there (is it the run folder of a cluster?)" if isinstance(exc, FileNotFoundError)
               else exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc))
        say(f"no running cluster in {args.run}: {why}", file=sys.stderr)
        return 2
    status = text == "status"
    why = state_problem(state, ("processes", "prefix", "endpoints") if status else tuple(_STATE_FIELDS))
    if why:
        say(f"no running cluster in {args.run}: {why}", file=sys.stderr)
        return 2
    if status:
        why = not_running(state)
        if why:  # the pids of an ended run may be other processes' by now
            say(f"no running cluster in {args.run}: {why}", file=sys.stderr)
            return 2
        for name, proc in sorted(state["processes"].items()):
            say(f"{name:10s} pid {proc.get('pid')}  {process_state(proc.get('pid'))}")
        say(f"router {state['endpoints']}  prefix {state['prefix']}  launcher pid {state.get('launcher_pid')}")
        return 0
    try:
        fault = parse(text, state["n"])
    except FaultError as exc:
        say(exc, file=sys.stderr)
        return 2
    if fault.at_s is not None or fault.at_epoch is not None:
        say(f"{text!r}: 'at=' is for a schedule given at launch (run_cluster.py --fault {text!r}); "
              f"a request here is applied when it is sent: give it without 'at=' "
              f"({' '.join(text.split()[1:])!r}) at the time you want", file=sys.stderr)
        return 2
    why = not_running(state)
    if why:
        say(f"no running cluster in {args.run}: {why}", file=sys.stderr)
        return 2
    from common.transport.cli import ZenohOptions, zenoh_words
    from common.transport.zenoh_transport import ZenohTransport

    keys = Keys(state["prefix"])
    opts = ZenohOptions(connect=tuple(state["endpoints"]), config_file=state.get("operator_config"),
                        prefix=state["prefix"], open_timeout=5.0)
    answers: list[Control] = []
    rid = f"{os.getpid()}-{time.time_ns()}"  # this request's id: the launcher applies it once
    try:
        transport = ZenohTransport(opts, name="faults")
    except (ConnectionError, ValueError) as exc:  # the router does not answer; a config that cannot be read
        say(f"cannot reach the cluster of {args.run}: {zenoh_words(exc)}", file=sys.stderr)
        return 1
    with transport as t:
        t.subscribe(keys.fault_log, lambda k, m: answers.append(m))
        end = time.monotonic() + args.timeout
        sent_at = -REQUEST_AGAIN
        while time.monotonic() < end and not any(a.args.get("id") == rid for a in answers):
            if time.monotonic() - sent_at >= REQUEST_AGAIN:
                # again and again until answered: a put made before this new session has learnt of
                # the launcher's subscriber, or an answer made before it has learnt of this one's,
                # is lost; the launcher answers a repeated request without applying it again
                t.publish(keys.fault_request, Control("fault", args={"spec": text, "id": rid}))
                sent_at = time.monotonic()
            t.poll(0.05)
    mine = [a for a in answers if a.args.get("id") == rid]
    if not mine:
        say(f"no answer from the launcher (pid {state.get('launcher_pid')}) within {args.timeout} s; it may have "
              "applied the fault all the same (its log, the run's summary): asking again applies it again",
              file=sys.stderr)
        return 1
    say(json.dumps(mine[0].args, indent=1))
    return 0 if mine[0].args.get("ok") else EXIT_REFUSED


if __name__ == "__main__":
    sys.exit(main())
