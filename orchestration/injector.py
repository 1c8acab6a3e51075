"""Faults applied by the launcher, which owns the processes and a session: kills, stops and
restarts of node processes, link faults, deteriorations, garbage and fuzz, a rogue member."""

from __future__ import annotations

import collections
import logging
import signal
import time

from common.transport.cli import ZenohOptions
from common.wire.messages import Control
from orchestration import garbage
from orchestration.processes import Abort, NodeProcess, process_state, signal_group, spawn, write_state

log = logging.getLogger(__name__)

#: requests whose answers the launcher keeps to answer their repeats (the command line repeats one
#: for at most its --timeout, a few seconds, so the newest few hundred are plenty)
ANSWERS_KEPT = 256


def reason(exc: BaseException) -> str:
    """Why a fault was not applied, in words: the message alone (no exception class names)."""
    return " ".join(str(exc).split()) or type(exc).__name__


#: junk payloads (garbage, fuzz) the launcher puts per turn of its loop (about 20 ms each)
JUNK_PER_TURN = 400
#: s after a stop fault's SIGSTOP during which its record alone says the node is frozen unless
#: /proc has shown it stopped: the process has to be scheduled to take the signal first (a loaded
#: host, a process in D state)
STOP_SETTLE = 5.0


class Injector:
    """Applies faults for the launcher (which owns the processes and a session)."""

    def __init__(self, scenario, opts, keys, transport, by_name, replaced, faulted, monitor, creds, connect, out,
                 everything):
        self.scenario, self.opts, self.keys, self.transport = scenario, opts, keys, transport
        self.by_name, self.replaced, self.faulted, self.monitor = by_name, replaced, faulted, monitor
        self.creds, self.connect, self.out, self.everything = creds, connect, out, everything
        self.restarts: dict[str, int] = {}
        #: node -> when (monotonic) a stop fault froze it, and no cont, kill or restart thawed it since
        #: (nor a SIGCONT from another shell: :meth:`frozen`)
        self.stopped: dict[str, float] = {}
        self._seen_stopped: set[str] = set()  # of those, the ones /proc has shown stopped since (:meth:`_unstop`)
        self.deaths = None  # orchestration.deaths.Deaths, set by the launcher once it follows deaths
        self.t_go = time.monotonic()
        self._members: dict[str, object] = {}  # node name -> a session with its credentials (junk, rogue)
        self._stranger_session: object = None  # rogue: a session without credentials (False: refused)
        #: junk still to put (publish_junk): (transport, key, payload, the counts to add it to)
        self._junk: collections.deque = collections.deque()
        self._answered: dict[str, dict] = {}  # request id -> its answer (requests: repeats are answered again)

    def frozen(self, p: NodeProcess) -> str | None:
        """Whether node process ``p`` is frozen: ``"fault"`` (by a stop fault of this launcher),
        ``"outside"`` (SIGSTOP or SIGTSTP from another shell) or None (it runs, or has exited).
        /proc has the last word where it can tell: a node a stop fault froze and someone
        continued from another shell (``kill -CONT``) runs again, and the stop is forgotten, so a
        later stop fault is applied and a cont fault refused. Until /proc has shown it stopped
        (within STOP_SETTLE of the stop), or where /proc cannot tell, the stop's record counts."""
        state = process_state(p.proc.pid)
        since = self.stopped.get(p.name)
        if state == "stopped":
            if since is not None:
                self._seen_stopped.add(p.name)
            return "fault" if since is not None else "outside"
        if since is None:
            return None
        if state == "unknown" or (state == "running" and p.name not in self._seen_stopped
                                  and time.monotonic() - since < STOP_SETTLE):
            return "fault"
        self._unstop(p.name)
        if state == "running":
            log.warning("%s was continued from outside after a stop fault froze it: it runs again", p.name)
        return None

    def _unstop(self, name: str) -> None:
        """Forget a stop fault's record of ``name`` (a cont, kill or restart; a continue from
        outside), and that /proc showed it stopped: a later stop starts afresh. A 'seen stopped'
        kept from an earlier stop took a new stop not yet delivered for a continue from outside."""
        self.stopped.pop(name, None)
        self._seen_stopped.discard(name)

    def prepare_junk(self) -> None:
        """Open, before the run starts, the sessions that :meth:`publish_junk` puts with (a
        ``garbage`` or ``fuzz`` fault is scheduled): opened when the fault fired, they held it back
        0.4-0.6 s, and a lockstep team ran on 25-80 epochs past the fault's epoch meanwhile. A
        session that cannot be opened now is logged; the fault tries again when due (and is
        refused then if it still cannot)."""
        from orchestration import fuzz

        try:
            self._owners([key for key, _ in fuzz.templates(self.keys, self.scenario.team.n,
                                                           len(self.scenario.prior.x0))])
        except Exception as exc:
            log.warning("the sessions for junk faults could not be opened ahead: %s", reason(exc))

    def _owners(self, keys: list[str]) -> dict[str, str]:
        """Key -> the node whose credentials put on it ("launcher": this session), with a session
        open for each (the first time, waiting for it to learn the subscribers)."""
        from orchestration import security

        owner: dict[str, str] = {}
        if self.creds is None:
            return owner
        for key in keys:
            if key not in owner:
                name = security.owner_of(self.keys.prefix, key)
                owner[key] = name if name in self.creds.node_configs else "launcher"
        self._open_as(sorted(set(owner.values()) - {"launcher"}))
        return owner

    def publish_junk(self, pairs: list[tuple[str, bytes]], counts: dict | None = None,
                     owner: dict[str, str] | None = None) -> None:
        """Malformed or fuzzed payloads (``garbage``, ``fuzz``), each put with the credentials of
        the node whose key it is, as a member with a bug would (the launcher's own may not put on
        the team's keys; ``orchestration.security``). Without credentials, from this session.
        They are queued: :meth:`pump_junk` puts them a slice per turn of the launcher's loop, so a
        large burst neither holds back the faults due after it nor stops the loop (``fuzz 2000``
        took 5-6 s in one go, which the loop took for being suspended). ``counts["sent"]`` grows as
        they go out. ``owner``: :meth:`_owners` of these keys, when the caller has it already."""
        owner = self._owners([key for key, _ in pairs]) if owner is None else owner
        for key, data in pairs:
            name = owner.get(key, "launcher")
            self._junk.append((self.transport if name == "launcher" else self._members[name], key, data, counts))
        self.pump_junk()

    def pump_junk(self, budget: int = JUNK_PER_TURN) -> int:
        """Put up to ``budget`` queued payloads (:meth:`publish_junk`); returns how many."""
        done = 0
        while self._junk and done < budget:
            transport, key, data, counts = self._junk.popleft()
            try:
                transport.publish_raw(key, data)
            except Exception as exc:  # a member's session gone bad: the rest of its bursts is dropped
                left = [j for j in self._junk if j[0] is transport]
                self._junk = collections.deque(j for j in self._junk if j[0] is not transport)
                log.warning("junk not put on %s: %s; %d more payloads of that session dropped", key,
                            reason(exc), len(left))
                continue
            if counts is not None:
                counts["sent"] = counts.get("sent", 0) + 1
            done += 1
            if done % 200 == 0:
                self.transport.poll(0.005)  # let the burst drain (and keep recording)
        return done

    def close(self) -> None:
        if self._junk:  # the run is over: what was not put yet is not (the records count what was)
            log.warning("the run ended with %d junk payloads not put yet (dropped; a fault's record counts "
                        "what was sent)", len(self._junk))
        self._junk.clear()
        for t in [*self._members.values(), self._stranger_session]:
            if t:
                t.close()
        self._members.clear()
        self._stranger_session = None

    def request(self, msg) -> None:
        """A fault asked for by ``python -m orchestration.faults``: applied, and answered on
        ``Keys.fault_log``. The command line repeats a request until it hears the answer, so a
        request whose id was answered before is answered again and not applied again."""
        from orchestration import faults as faultlib

        ok = isinstance(msg, Control) and msg.command == "fault"
        spec = str(msg.args.get("spec", "")) if ok else ""
        rid = msg.args.get("id") if ok else None
        answer = self._answered.get(rid) if isinstance(rid, str) else None
        if answer is None:
            try:
                fault = faultlib.parse(spec, self.scenario.team.n)
                rec = self.apply(fault)
                answer = {"spec": spec, "ok": True, "epoch": rec.epoch, "result": rec.result}
            except Abort as exc:  # the node had died on its own and --on-death abort: the run ends, answered
                self.transport.publish(self.keys.fault_log, Control("fault_done", args={
                    "spec": spec, "ok": False, "error": "the run is ending: " + "; ".join(exc.reasons),
                    **({"id": rid} if isinstance(rid, str) else {})}))
                raise
            except Exception as exc:  # a bad request must not end the run
                answer = {"spec": spec, "ok": False, "error": reason(exc)}
            if isinstance(rid, str):
                answer["id"] = rid
                self._answered[rid] = answer
                while len(self._answered) > ANSWERS_KEPT:  # the oldest: its command line has long had its answer
                    del self._answered[next(iter(self._answered))]
        self.transport.publish(self.keys.fault_log, Control("fault_done", args=answer))

    def apply(self, fault):
        """Apply ``fault`` now and record it (:class:`FaultMonitor`); what cannot be applied (a node
        this launcher did not start, a restart that cannot spawn) raises, and is logged as refused."""
        try:
            rec = self._apply(fault)
        except Abort:  # the node had died on its own, and --on-death abort: the run fails
            raise
        except Exception as exc:
            log.warning("fault refused: %s (%s)", fault.text, reason(exc))
            raise
        log.warning("fault: %s", fault.text)
        return rec

    def _apply(self, fault):
        from orchestration import faults as faultlib

        n = self.scenario.team.n
        result: dict = {}
        junk: list[tuple[str, bytes]] | None = None  # garbage, fuzz: the payloads to put
        now = time.monotonic()
        epoch = self.monitor.epoch  # the epoch it is applied at (a burst takes a while to put)
        if fault.node is not None:
            p = self.by_name.get(fault.node)
            if p is None or p.proc is None:
                raise ValueError(f"{fault.node}: not started by this launcher")
            gone = p.proc.poll() is not None
            if gone and self.deaths is not None and p.name not in self.faulted:
                self.deaths.died(p, now)  # it died on its own, not swept yet: that is a death
            if gone and fault.action in ("kill", "stop", "cont"):
                # refused before the cancel below: a restart --on-death scheduled for it stays scheduled
                own = self.deaths is not None and any(d.node == p.name and d.pid == p.proc.pid
                                                      for d in self.deaths.records)
                how = f"it died on its own, exit code {p.proc.returncode}" if own else "killed by an earlier fault"
                raise ValueError(f"{fault.node} is not running ({how}): nothing to {fault.action}")
            frozen = self.frozen(p)
            if fault.action == "stop" and frozen:  # a no-op, and its record would take the first stop's timings
                how = "by an earlier fault" if frozen == "fault" else "by a signal from outside"
                raise ValueError(f"{fault.node} is stopped already ({how}): nothing to stop")
            if fault.action == "cont" and not frozen:  # its record would take a later rejoin's timings
                raise ValueError(f"{fault.node} is not stopped: nothing to cont")
            if fault.action in ("kill", "restart") and self.deaths is not None:
                self.deaths.cancel(p.name)
            self._unstop(p.name)
            if fault.action == "stop":
                self.stopped[p.name] = time.monotonic()
            if fault.action == "kill":
                signal_group(p, signal.SIGKILL)
                p.proc.wait()
                self.faulted.add(p.name)
            elif fault.action == "stop":
                signal_group(p, signal.SIGSTOP)
            elif fault.action == "cont":
                signal_group(p, signal.SIGCONT)
            elif fault.action == "restart":
                if p.proc.poll() is None:
                    signal_group(p, signal.SIGKILL)
                    p.proc.wait()
                self.faulted.add(p.name)  # killed by us: not a death of its own, should the start fail
                now = time.monotonic()
                result["pid"] = self.respawn(p)
        elif fault.action in ("drop", "restore", "delay", "partition", "heal"):
            from common.transport.linkemu import parse_link_specs

            # a request of the command line (a schedule's was checked before the run started)
            faultlib.check_lockstep_delay(fault, self.scenario, parse_link_specs(self.opts.link_specs, n))
            self.transport.publish(self.keys.fault_link, faultlib.link_control(fault, n))
        elif fault.action == "deteriorate":
            scale = float(fault.args[1]) if len(fault.args) > 1 else 0.0
            self.transport.publish(self.keys.control, Control("deteriorate", robot=fault.robot, value=scale))
        elif fault.action == "garbage":
            junk = garbage.payloads(self.keys, n, s=len(self.scenario.prior.x0), seed=self.scenario.run.seed)
            result["queued"] = len(junk)
        elif fault.action == "fuzz":
            from orchestration import fuzz

            junk = fuzz.payloads(self.keys, n, int(fault.args[0]), s=len(self.scenario.prior.x0),
                                 seed=self.scenario.run.seed + len(self.monitor.records))
            result["queued"] = len(junk)
        elif fault.action == "rogue":
            result = self._rogue(fault.robot)
        # a burst's sessions open first (one that cannot: refused, not recorded)
        owner = self._owners([key for key, _ in junk]) if junk is not None else None
        rec = self.monitor.applied(fault, now, result, epoch=epoch)
        if junk is not None:
            rec.result["sent"] = 0
            self.publish_junk(junk, rec.result, owner)  # counted in the record as it goes out
        return rec

    def respawn(self, p: NodeProcess) -> int:
        """Start a dead node again: a robot with ``--rejoin``, the base station with ``--recover``,
        the target with ``--resume-after`` the last epoch whose truth was seen. Returns the pid."""
        self.replaced.append(NodeProcess(p.name, p.argv, p.log_path, p.proc, cpu=p.cpu))
        count = self.restarts[p.name] = self.restarts.get(p.name, 0) + 1
        role = p.name.split("/")[0]
        argv = list(p.argv)
        if "--resume-after" in argv:  # a target restarted before: the new epoch replaces the old
            at = argv.index("--resume-after")
            del argv[at:at + 2]
        flag = {"robot": ["--rejoin"], "base": ["--recover"],
                "target": ["--resume-after", str(self.monitor.epoch)]}.get(role, [])
        p.argv = [a for a in argv if a not in ("--rejoin", "--recover")] + flag
        p.log_path = p.log_path.with_name(f"{p.name.replace('/', '_')}.restart{count}.log")
        if self.deaths is not None:
            self.deaths.token_gone.pop(p.name, None)  # the old process's token, not the new one's
        spawn(p)
        self.faulted.discard(p.name)
        self._unstop(p.name)  # a restart after a death of its own (Deaths.restart_due) too
        write_state(self.out, self.scenario, self.opts, self.connect, self.everything, self.creds)
        return p.proc.pid

    def prepare_rogue(self, robots: list[int]) -> None:
        """Open, before the run starts, the sessions a ``rogue`` fault puts with: each robot's (its
        credentials) and a stranger's (none). Opened when the fault fired, with the waits for
        them to learn the subscribers, they held the launcher's loop about 1 s, and a lockstep
        team ran on some 50 epochs meanwhile, past the faults due after it. One that cannot be
        opened now is logged; the fault opens it when due."""
        try:
            self._open_as([f"robot/{robot}" for robot in robots])
            self._stranger()
        except Exception as exc:
            log.warning("the sessions for rogue faults could not be opened ahead: %s", reason(exc))

    def _open_as(self, names: list[str]) -> None:
        """A session in ``_members`` for each of the nodes ``names``, with its credentials (without
        credentials: the run's Zenoh configuration); those opened now are given the time to learn
        the subscribers from the router (:meth:`_learn_subscribers`), once for all of them."""
        from common.transport.zenoh_transport import ZenohTransport

        fresh = [name for name in names if name not in self._members]
        for name in fresh:
            config_file = str(self.creds.node_configs[name]) if self.creds else self.opts.zenoh_config
            member = ZenohOptions(connect=self.connect, config_file=config_file, prefix=self.opts.prefix,
                                  open_timeout=5.0)
            self._members[name] = ZenohTransport(member, name=f"as-{name.replace('/', '-')}")
        if fresh:
            self._learn_subscribers()

    def _stranger(self):
        """A session without credentials, opened once; None when the router refused it (auth at work)."""
        from common.transport.zenoh_transport import ZenohTransport

        if self._stranger_session is None:
            stranger = ZenohOptions(connect=self.connect, prefix=self.opts.prefix, open_timeout=0.3)
            try:
                self._stranger_session = ZenohTransport(stranger, name="stranger")
            except ConnectionError:
                self._stranger_session = False
        return self._stranger_session or None

    def _learn_subscribers(self) -> None:
        """Let sessions opened just now learn the subscribers from the router (and keep recording)."""
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            self.transport.poll(0.02)

    def _rogue(self, robot: int) -> dict:
        """A team member's forgeries, then a stranger without credentials (ACL and auth at work)."""
        import numpy as np

        from common.maths.graphs import complete_graph
        from common.wire.messages import Heartbeat, Measurement, Plan

        n = self.scenario.team.n
        s = len(self.scenario.prior.x0)
        t0 = time.monotonic()
        result: dict = {"robot": robot}
        other = (robot + 1) % n
        forged = [
            (self.keys.plan, Plan(ROGUE_PLAN_VER, 0, complete_graph(n).astype(bool), np.full((n, n), 1.0 / n),
                                  None, "rogue", robot, 0)),
            (self.keys.heartbeat(other), Heartbeat(0, other, 1.0, np.eye(s), np.zeros(s), np.eye(s), np.zeros(3),
                                                   ROGUE_PLAN_VER, True)),
            (self.keys.measurement(other), Measurement(10 ** 6, other, np.zeros(s), np.eye(s))),
            (self.keys.control, Control("stop")),
        ]
        self._open_as([f"robot/{robot}"])  # opened here only when not prepared (asked for during the run)
        member = self._members[f"robot/{robot}"]
        for key, msg in forged:
            member.publish(key, msg)
        result["forged"] = [k for k, _ in forged]
        stranger = self._stranger()
        if stranger is not None:
            stranger.publish(self.keys.plan, forged[0][1])
        result["anonymous_refused"] = stranger is None
        result["held_s"] = round(time.monotonic() - t0, 4)  # the launcher's loop waited this long
        return result


ROGUE_PLAN_VER = 10 ** 6  # the version of a forged plan: no base station ever reaches it
