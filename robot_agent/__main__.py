"""A tracker in its own process: ``python -m robot_agent --id 3 --scenario-json run/scenario.json
--connect tcp/127.0.0.1:7447``. Never imports cvxpy (the solvers live in the base station).
With ``--plan-pubkey HEX`` it drops plans the base station did not sign (:mod:`common.wire.signing`)."""

from __future__ import annotations

import logging
import sys
import time

from common.errors import UsageError
from common.wire.keys import Keys
from common.transport.linkemu import LinkEmulator
from common.transport.shell import main_for
from robot_agent.node import RobotNode


def _extra(p) -> None:
    p.add_argument("--id", type=int, required=True, help="this tracker's label, 0 .. n-1")
    p.add_argument("--rejoin", action="store_true",
                   help="a restart mid-run: start the filter from a teammate's estimate, not the prior")
    p.add_argument("--link", action="append", default=[], metavar="I-J=DELAY_MS[,JITTER_MS[,LOSS]]",
                   help="emulated quality of the link between robots I and J (repeatable); "
                        "other links use the scenario's [link] table")
    p.add_argument("--plan-pubkey", default=None, metavar="HEX",
                   help="the base station's Ed25519 public key (64 hex digits): plans not signed by it "
                        "are dropped (common.wire.signing); without it plans are not checked")


def _make(args, scenario):
    if not 0 <= args.id < scenario.team.n:
        raise UsageError("--id", f"{args.id} is not a robot of this team (labels 0-{scenario.team.n - 1})")
    verifier = None
    if args.plan_pubkey:
        from common.wire import signing

        verifier = signing.verifier_from_hex(args.plan_pubkey)  # ValueError: one line, exit 2 (common.transport.shell)
    return args.id, RobotNode(args.id, scenario, Keys(args.prefix), rejoin=args.rejoin, verifier=verifier)


def _link(args, scenario, robot):
    return LinkEmulator.for_robot(scenario, robot, args.link)


_link_faults: list = []


def _ask_for_plan(transport, host) -> None:
    """A late joiner asks the base station for the current plan instead of waiting for a push.
    Also listens for link faults (``orchestration.faults``), applied to this robot's link emulator."""
    keys = host.node.keys
    transport.subscribe(keys.fault_link, lambda k, m: _link_faults.append(m))
    try:
        for key, plan in transport.query(keys.plan, timeout=0.5):
            host._deliver(key, plan)
    except Exception as exc:  # no base station yet: the pushes will come
        import logging

        logging.getLogger("robot_agent").info("plan query failed: %s", exc)


_served = {"ver": None}
_asked = {"at": 0.0}
REASK_EVERY = 1.0  # s: a robot that holds no plan message asks again (the base station may be restarting)


def _apply_link_faults(transport, host) -> None:
    while _link_faults:
        msg = _link_faults.pop(0)
        if getattr(msg, "command", None) != "link":
            continue
        if transport.link is None:
            from common.scenario.config import Link

            transport.link = LinkEmulator(host.node.id, Link())
        try:
            transport.link.apply_fault(str(msg.args.get("mode")), msg.args.get("pairs", []),
                                       float(msg.args.get("delay_ms", 0.0)))
        except (TypeError, ValueError) as exc:
            import logging

            logging.getLogger("robot_agent").warning("bad link fault %s: %s", msg.args, exc)


def _serve_plan(transport, host) -> None:
    """Answer a restarted base station's question 'which plan do you hold?'; apply link faults. A
    rejoining robot that has not received a plan yet asks for it again every ``REASK_EVERY`` s:
    the plan it started with may no longer be the team's."""
    _apply_link_faults(transport, host)
    node = host.node
    if node.rejoin and node.latest_plan is None and time.monotonic() - _asked["at"] >= REASK_EVERY:
        _asked["at"] = time.monotonic()
        try:
            for key, plan in transport.query(node.keys.plan, timeout=0.2):
                host._deliver(key, plan)
        except Exception as exc:  # no base station yet: ask again later
            logging.getLogger("robot_agent").info("plan query failed: %s", exc)
    plan = node.latest_plan
    if plan is not None and _served["ver"] != plan.ver:
        transport.serve(host.node.keys.robot_plan(host.node.id), plan)
        _served["ver"] = plan.ver


def main(argv: list[str] | None = None) -> int:
    return main_for("robot", _make, __doc__, extra_args=_extra, link_for=_link, after_open=_ask_for_plan,
                    after_step=_serve_plan, argv=argv)


if __name__ == "__main__":
    sys.exit(main())
