"""Deaths of node processes during a run (issue 14): each one recorded, then the run goes on
(``continue``), the node is started again after a backoff (``restart``) or the run fails (``abort``)."""

from __future__ import annotations

import logging
import signal
import time
from dataclasses import dataclass

from common.transport.shell import EXIT_ORPHANED  # what a node exits with once it has lost the launcher
from orchestration.processes import Abort, NodeProcess

log = logging.getLogger(__name__)

RESTART_WINDOW = 60.0  # s: restarts of one node counted against max_restarts (older ones forgotten)
RESTART_BACKOFF = (0.25, 4.0)  # s: the first restart's delay, doubled per recent restart, capped
#: s after this launcher's own token vanished at the router before it ends the run itself: the
#: nodes' code-3 exits, which name the first of them in the reason, usually come well before
TOKEN_GRACE = 2.0
#: s between the end of a pause of this launcher and its token's loss within which the pause is its cause
PAUSE_NEAR = 5.0
#: s a node started elsewhere (--no-spawn) has been gone before it is judged dead: its token's loss
#: can come a moment before the launcher's own (a router SIGKILLed: every token vanishes at
#: once), and was taken for a death of its own
VANISH_GRACE = 1.0


@dataclass
class Death:
    """A node process that exited on its own during a run: what the launcher knows of it."""

    node: str
    pid: int | None  # None: a node this launcher did not start that never reported its pid
    #: the process's exit code; negative: the signal that ended it (Popen's convention); None: a
    #: node this launcher did not start (``--no-spawn``), known gone by its liveliness alone
    exit_code: int | None
    wall_time: float  # time.time() when it was first noticed
    epoch: int  # the last epoch whose truth the launcher had seen
    noticed_by: str  # "liveliness" (its token vanished first) or "waitpid" (the launcher saw the exit first)
    record: object  # its FaultRecord (the monitor times the repair plan on it)
    action: str = ""  # continue | restart | abort | ended (the target lost for good)
    restart_after_s: float | None = None  # the backoff before the restart
    restarted_pid: int | None = None
    restart: object = None  # the restart's FaultRecord (the monitor times the rejoin on it)

    @property
    def signal(self) -> str | None:
        return signal_name(self.exit_code)

    def describe(self) -> str:
        if self.exit_code is None:
            pid = f"pid {self.pid}" if self.pid is not None else "its pid never reported"
            return (f"{self.node} ({pid}) is gone after epoch {self.epoch}: its liveliness token vanished "
                    "(not started by this launcher: how it ended is not known here)")
        how = self.signal or f"exit code {self.exit_code}"
        return f"{self.node} (pid {self.pid}) died of {how} after epoch {self.epoch}"

    def row(self) -> dict:
        rec, rst = self.record, self.restart
        return {"node": self.node, "pid": self.pid, "exit_code": self.exit_code, "signal": self.signal,
                "wall_time": self.wall_time, "epoch": self.epoch, "noticed_by": self.noticed_by,
                "action": self.action, "detected_time": rec.detected_s, "plan_ver": rec.plan_ver,
                "repair_active_time": rec.active_s, "restart_after_time": self.restart_after_s,
                "restarted_pid": self.restarted_pid,
                "rejoin_plan_time": None if rst is None else rst.plan_s,
                "rejoin_active_time": None if rst is None else rst.active_s}


def signal_name(exit_code: int | None) -> str | None:
    """The signal that ended a process from its (Popen) exit code, e.g. ``SIGKILL`` for -9; None
    for a process that exited."""
    if exit_code is None or exit_code >= 0:
        return None
    try:
        return signal.Signals(-exit_code).name
    except ValueError:
        return f"signal {-exit_code}"


def how_it_ended(exit_code: int) -> str:
    """``died of SIGKILL`` or ``exited with code 1``."""
    name = signal_name(exit_code)
    return f"died of {name}" if name else f"exited with code {exit_code}"


class Deaths:
    """What the launcher does when a node process exits on its own (``ClusterOptions.on_death``).

    A death is recorded as a fault (a :class:`Death` and a ``FaultRecord`` with action ``died``,
    so the monitor times the base station's repair as for an injected kill). ``continue``: the
    node stays dead. ``restart``: it is started again (:meth:`Injector.respawn`) after a backoff
    that doubles with each restart in the last ``RESTART_WINDOW`` s, at most
    ``opts.max_restarts`` of them; past that it stays dead. ``abort``: the run fails, as before
    issue 14."""

    def __init__(self, opts, monitor, injector, faulted: set[str],
                 token_gone: dict[str, tuple[float, int]]):
        self.opts, self.monitor, self.injector = opts, monitor, injector
        self.faulted, self.token_gone = faulted, token_gone
        self.records: list[Death] = []
        self.notes: list[str] = []
        self._due: dict[str, tuple[float, Death]] = {}  # node -> (when to restart, its death)
        self._restarted_at: dict[str, list[float]] = {}
        self._down_since: float | None = None
        self._down = 0.0
        self.router_died = False
        self.orphans: list[str] = []  # nodes that exited (EXIT_ORPHANED): they lost the router, or this launcher
        self.launcher_lost = False  # nodes exited so after this process had not run for a lease: they lost it
        #: (seconds, epoch, when it ended) of each pause of the launcher's loop past SUSPENDED_GAP (Ctrl-Z,
        #: SIGSTOP), told by the launcher (:meth:`paused`): the evidence that code-3 exits after one are its doing
        self._pauses: list[tuple[float, int, float]] = []
        #: the epoch after which this launcher's own liveliness token vanished at the router (the
        #: router frozen or out of reach past the session lease: :meth:`token_lost`), the other
        #: evidence that code-3 exits after it are no deaths of the nodes' own
        self.lost_token_at: int | None = None
        self._lost_token_since: float | None = None  # when (monotonic) it vanished
        #: when (monotonic) the team lost the router (its death found) or this launcher (its token's
        #: loss, else the end of the pause that lost it): the nodes' own exits are counted from there
        self.lost_at: float | None = None

    def sweep(self, gone: list[NodeProcess], now: float, router: NodeProcess | None,
              final: bool = False) -> str | None:
        """Record every process in ``gone`` (all of them, before an abort is raised); returns why
        the run cannot go on when the router is among them. ``final``: the run is over, so nothing
        is restarted and nothing aborts. A node that exits with ``EXIT_ORPHANED`` after the router
        died, or after this launcher did not run for a while (:meth:`paused`: suspended past the
        session lease) or its own token vanished at the router (:meth:`token_lost`), lost the
        launcher: no death of its own. It is listed in one note (:meth:`final_notes`), and in the
        later cases the run cannot go on either (the reason returned). Without such evidence a
        code-3 exit is a death like any other (a node frozen
        past its lease exits so as it thaws, finding the launcher's token gone)."""
        reason, abort = None, []
        if router is not None and router in gone:  # first: the nodes' exits that follow are its doing
            self.faulted.add(router.name)
            self.router_died = True
            self.lost_at = now
            reason = (f"the Zenoh router (pid {router.proc.pid}) {how_it_ended(router.proc.returncode)} "
                      f"after epoch {self.monitor.epoch}")
            log.warning("%s", reason)
        for p in gone:
            if p is router:
                continue
            if p.proc.returncode == EXIT_ORPHANED and (self.router_died or self._lost_it()):
                reason = reason or self._lost_launcher(p.name)
                self._orphan(p.name)
                continue
            try:
                self.died(p, now, final)
            except Abort as exc:
                abort += exc.reasons
        if abort:
            raise Abort(abort)
        return reason

    def paused(self, seconds: float, epoch: int) -> None:
        """The launcher's loop did not run for ``seconds`` (more than SUSPENDED_GAP) after ``epoch``."""
        self._pauses.append((seconds, epoch, time.monotonic()))
        log.warning("this launcher did not run for %.1f s after epoch %d (suspended?)", seconds, epoch)

    def token_lost(self, epoch: int) -> None:
        """This launcher's own liveliness token vanished at the router after ``epoch``: every node
        sees it gone too, and exits (EXIT_ORPHANED). Its session outlived a lease without the router
        (a router frozen by SIGSTOP, a link cut), or the launcher was suspended (:meth:`paused`)."""
        if self.lost_token_at is None:
            self.lost_token_at = epoch
            self._lost_token_since = time.monotonic()
            log.warning("this launcher's liveliness token vanished at the router after epoch %d", epoch)

    def token_verdict(self, now: float) -> str | None:
        """The reason the run ends once this launcher's own token vanished at the router
        ``TOKEN_GRACE`` ago and no node's exit has ended the run yet (None before, and after).

        Whether a node exits then is a race: one whose session came back (and the launcher's token
        with it) before its loop looked at the token stays. Some exit, some stay, or none does;
        the launcher cannot tell which of them still holds a whole team, so it ends the run itself
        (the nodes that stayed are stopped), always the same way, rather than go on only if
        no node happened to look in time."""
        if (self._lost_token_since is None or self.router_died or self.launcher_lost
                or now - self._lost_token_since < TOKEN_GRACE):
            return None
        return self._lost_launcher(None)

    def _lost_it(self) -> bool:
        """Whether there is evidence that the nodes lost this launcher: a pause of its own, or its token gone."""
        return bool(self._pauses) or self.lost_token_at is not None

    def _cause_pause(self) -> tuple[float, int, float] | None:
        """The pause of this launcher that lost it the nodes: the longest one, unless its own token
        vanished, then the longest of those that ended within PAUSE_NEAR of that (the session cut
        comes to light as the launcher thaws); None: the token vanished though the launcher ran,
        as with a router frozen well after a pause too short to lose the session."""
        since = self._lost_token_since
        pauses = [p for p in self._pauses if since is None or abs(p[2] - since) <= PAUSE_NEAR]
        if not pauses:
            return None
        return max(pauses, key=lambda p: p[0])

    def _lost_launcher(self, first: str | None) -> str | None:
        """The reason the run ends, the first time nodes are found to have lost this launcher
        (``first``: the node found first, None when none has exited yet)."""
        if self.router_died or self.launcher_lost:
            return None
        self.launcher_lost = True
        first = f"{first} first" if first else f"none had exited within {TOKEN_GRACE:.0f} s"
        pause = self._cause_pause()
        self.lost_at = (self._lost_token_since if self._lost_token_since is not None
                        else pause[2] if pause is not None else time.monotonic())
        if pause is not None:
            seconds, epoch, _ = pause
            reason = (f"the nodes lost this launcher ({first}): it did not run for {seconds:.0f} s after "
                      f"epoch {epoch} (suspended?), longer than the session lease, so its liveliness token vanished")
        else:
            # its own router's death is found first (sweep), so only a freeze is left to suspect there
            guess = ("its router frozen longer than the session lease?" if not self.opts.connect
                     else "a router of yours that died, or a router frozen or out of reach longer than the "
                          "session lease?")
            reason = (f"the nodes lost this launcher ({first}): its liveliness token vanished at the router "
                      f"after epoch {self.lost_token_at}, though this launcher ran ({guess})")
        log.warning("%s", reason)
        return reason

    def _orphan(self, name: str) -> None:
        self.faulted.add(name)
        self.token_gone.pop(name, None)
        self.cancel(name)
        self.orphans.append(name)

    def final_notes(self) -> list[str]:
        """The notes of the run: one per death, and one line for the nodes the router's death took along."""
        if not self.orphans:
            return list(self.notes)
        why = "after the router died" if self.router_died else "after they lost this launcher"
        return self.notes + [f"{why}, {len(self.orphans)} node processes exited because it was gone "
                             f"(exit code {EXIT_ORPHANED}, not deaths of their own): {', '.join(self.orphans)}"]

    def cancel(self, name: str) -> None:
        """A fault took over the node (killed or restarted it): no restart of ours is due."""
        self._due.pop(name, None)

    def died(self, p: NodeProcess, now: float, final: bool = False) -> None:
        """A process this launcher started has exited on its own."""
        self._record(p.name, p.proc.pid, p.proc.returncode, now, final, p)

    def vanished(self, names, now: float, pids: dict[str, int], final: bool = False) -> str | None:
        """Nodes this launcher did not start (``--no-spawn``) whose liveliness token vanished (the
        caller gives those in ``token_gone`` and not yet recorded). After a pause of this launcher
        (:meth:`paused`), or once its own token vanished at the router (:meth:`token_lost`), they
        exited because they lost it, as the processes it started do: no
        deaths of their own, and the reason the run cannot go on is returned (once). Otherwise
        they are deaths as far as the launcher can tell, with the pid of their last report
        (``pids``) and no exit code; nothing restarts them. One whose token comes back is the
        launcher's to take off ``faulted`` again (a node restarted by hand). Nothing is recorded
        once the router died (the run ends with it). A node gone less than ``VANISH_GRACE`` is
        judged at a later call (unless ``final``), when the evidence of a lost launcher is in."""
        if self.router_died:
            return None
        if self._lost_it():
            reason = self._lost_launcher(names[0])
            for name in names:
                self._orphan(name)
            return reason
        names = [name for name in names if final or name not in self.token_gone
                 or now - self.token_gone[name][0] >= VANISH_GRACE]
        abort: list[str] = []
        for name in names:  # every one recorded, then one abort naming them all (as sweep does)
            try:
                self._record(name, pids.get(name), None, now, final, None)
            except Abort as exc:
                abort += exc.reasons
        if abort:
            raise Abort(abort)
        return None

    def _record(self, name: str, pid: int | None, exit_code: int | None, now: float, final: bool,
                p: NodeProcess | None) -> None:
        """One death; ``p``: the process, when this launcher started it (None: a node started elsewhere)."""
        from orchestration.faults import Fault

        gone_at, epoch = self.token_gone.pop(name, (None, self.monitor.epoch))
        first = min(gone_at, now) if gone_at is not None else now
        role, node_id = name.split("/")
        robot = int(node_id) if role == "robot" else -1
        rec = self.monitor.applied(Fault("died", (role, node_id), text=f"died: {name}"), first,
                                   {"node": name, "pid": pid, "exit_code": exit_code}, robot=robot)
        rec.epoch = epoch
        d = Death(name, pid, exit_code, time.time() - (now - first), epoch,
                  "liveliness" if gone_at is not None and gone_at < now else "waitpid", rec)
        self.records.append(d)
        self.faulted.add(name)
        log.warning("%s", d.describe())
        if name == "target/0":
            self._down_since = first
        if final:
            d.action = "none (the run was ending)"
            self.notes.append(f"{d.describe()}: {d.action}")
            return
        if self.opts.on_death == "abort":
            d.action = "abort"
            line = f"{d.describe()}; --on-death abort"
            raise Abort([p.with_tail(line) if p is not None else line])
        recent = [t for t in self._restarted_at.get(name, []) if now - t < RESTART_WINDOW]
        if p is None:  # not ours to start again
            d.action = "ended" if name == "target/0" else "continue (not started by this launcher)"
        elif self.opts.on_death == "restart" and len(recent) < self.opts.max_restarts:
            lo, hi = RESTART_BACKOFF
            d.action = "restart"
            d.restart_after_s = min(hi, lo * 2 ** len(recent))
            self._due[name] = (now + d.restart_after_s, d)
        else:
            d.action = "continue" if self.opts.on_death == "continue" else "continue (restart cap reached)"
            if name == "target/0":
                d.action = "ended"
        self.notes.append(f"{d.describe()}: {d.action}")

    def restart_due(self, now: float) -> None:
        from orchestration.faults import Fault

        for name, (when, d) in list(self._due.items()):
            if now < when:
                continue
            del self._due[name]
            p = self.injector.by_name[name]
            if p.proc is not None and p.proc.poll() is None:
                continue  # running again already (a fault restarted it)
            role, node_id = name.split("/")
            d.restart = self.monitor.applied(Fault("restart", (role, node_id), text=f"restart after death: {name}"),
                                             now, {"node": name}, robot=int(node_id) if role == "robot" else -1)
            d.restarted_pid = self.injector.respawn(p)
            self._restarted_at.setdefault(name, []).append(now)
            log.warning("%s restarted (pid %d)", name, d.restarted_pid)
            if name == "target/0" and self._down_since is not None:
                self._down += now - self._down_since
                self._down_since = None

    def pending(self, name: str) -> bool:
        return name in self._due

    def outage(self, name: str, now: float) -> bool:
        """Whether ``name`` is dead with a restart to come, or was restarted in the last 10 s."""
        return name in self._due or any(now - t < 10.0 for t in self._restarted_at.get(name, []))

    @property
    def target_down(self) -> float:
        """Seconds the target spent dead so far (a realtime run's time limit grows by as much)."""
        return self._down + (0.0 if self._down_since is None else time.monotonic() - self._down_since) + \
            5.0 * len(self._restarted_at.get("target/0", []))  # a restarted target's start-up
