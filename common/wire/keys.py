"""The key layout, in one place.

Every key lives under a run prefix (default ``rt``) so that several clusters can share a router.

=========================================  ==============  ==========================
key                                        publisher       message
=========================================  ==============  ==========================
``{p}/target/truth``                       target          :class:`Truth`
``{p}/target/meas/{i}``                    target          :class:`Measurement`
``{p}/link/{i}/{j}``                       robot i         :class:`Consensus` to j
``{p}/robot/{i}/heartbeat``                robot i         :class:`Heartbeat`
``{p}/plan``                               base station    :class:`Plan`
``{p}/bs/ack``                             base station    :class:`EpochAck`
``{p}/bs/event``                           base station    :class:`EventReport`
``{p}/ctl``                                launcher        :class:`Control`
``{p}/alive/{role}/{id}``                  every node      liveliness token
``{p}/robot/{i}/plan``                     robot i         :class:`Plan` it holds (served)
``{p}/shell``                              launcher        :class:`Control` to node shells
``{p}/shell/stats/{role}/{id}``            every node      :class:`Control` ('stats')
``{p}/fault/link``                         launcher        :class:`Control` ('link')
``{p}/faultreq``                           operator        :class:`Control` ('fault')
``{p}/faultlog``                           launcher        :class:`Control` ('fault_done')
``{p}/viewer/up``                          viewer          liveliness token
=========================================  ==============  ==========================

Every key is built here (:class:`Keys`) and parsed here (:meth:`Keys.robot_of_token`,
:meth:`Keys.node_of_token`, :meth:`Keys.owner_of`, :func:`message_rule`, :func:`wake_key`), so
the strings above exist in one module; tests, the router's ACL and multi-host users depend on
them staying as they are.
"""

from __future__ import annotations

import functools

from common.wire.messages import Consensus, Control, EpochAck, EventReport, Heartbeat, Measurement, Plan, Truth

DEFAULT_PREFIX = "rt"
WAKE = "_wake"  # a chunk no node publishes under (see wake_key)


def check_prefix(prefix: str) -> str:
    """``prefix`` if Zenoh takes it as the start of a concrete key; else ValueError saying why
    (the flags' checks name the flag: ``--prefix``). Zenoh forbids '?', '#', a '$' and empty
    chunks in every key; '*' would make the run's keys wildcards."""
    chunks = str(prefix).split("/")
    if not prefix or any(not c or any(ch in c for ch in "*$?#") for c in chunks):
        raise ValueError(f"{prefix!r}: must be key chunks separated by '/', without empty chunks or the "
                         "characters * $ ? #")
    if not is_utf8(prefix):
        raise ValueError(f"{prefix!r}: must be valid UTF-8 text (Zenoh keys are)")
    return prefix


def is_utf8(text: str) -> bool:
    """Whether ``text`` encodes as UTF-8: argv bytes that are not (a Latin-1 terminal's) come as
    surrogates, which no Zenoh key, endpoint or JSON config can hold."""
    try:
        str(text).encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


class Keys:
    """Key expressions for one run prefix."""

    def __init__(self, prefix: str = DEFAULT_PREFIX):
        try:
            self.prefix = check_prefix(prefix)
        except ValueError as exc:
            raise ValueError(f"key prefix {exc}") from None

    # --- concrete keys -----------------------------------------------------------------
    @property
    def truth(self) -> str:
        return f"{self.prefix}/target/truth"

    def measurement(self, robot: int) -> str:
        return f"{self.prefix}/target/meas/{robot}"

    def link(self, sender: int, receiver: int) -> str:
        return f"{self.prefix}/link/{sender}/{receiver}"

    def heartbeat(self, robot: int) -> str:
        return f"{self.prefix}/robot/{robot}/heartbeat"

    @property
    def plan(self) -> str:
        return f"{self.prefix}/plan"

    @property
    def ack(self) -> str:
        return f"{self.prefix}/bs/ack"

    @property
    def event(self) -> str:
        return f"{self.prefix}/bs/event"

    @property
    def control(self) -> str:
        return f"{self.prefix}/ctl"

    def alive(self, role: str, node_id: int | str = 0) -> str:
        return f"{self.prefix}/alive/{role}/{node_id}"

    def robot_plan(self, robot: int) -> str:
        """Where robot i serves the plan it holds (a restarted base station asks every robot)."""
        return f"{self.prefix}/robot/{robot}/plan"

    @property
    def shell(self) -> str:
        """The launcher's commands to every node shell ('report', 'exit')."""
        return f"{self.prefix}/shell"

    def stats(self, role: str, node_id: int | str) -> str:
        """Where a node shell publishes its process's counters."""
        return f"{self.prefix}/shell/stats/{role}/{node_id}"

    @property
    def fault_link(self) -> str:
        """Link faults, from the launcher to the robots' link emulators."""
        return f"{self.prefix}/fault/link"

    @property
    def fault_request(self) -> str:
        """A fault asked for by ``python -m orchestration.faults``."""
        return f"{self.prefix}/faultreq"

    @property
    def fault_log(self) -> str:
        """The launcher's answers to fault requests."""
        return f"{self.prefix}/faultlog"

    @property
    def launcher_alive(self) -> str:
        """The launcher's liveliness token."""
        return self.alive("launcher", 0)

    @property
    def viewer_up(self) -> str:
        """The viewer's liveliness token (outside ``alive/``: the viewer is no team member)."""
        return f"{self.prefix}/viewer/up"

    # --- parsing -------------------------------------------------------------------------
    def robot_of_token(self, key: str, n: int) -> int | None:
        """The robot label of a liveliness key ``{p}/alive/robot/{i}``, None for any other key or
        a label outside the team of n."""
        head, _, label = key.rpartition("/")
        if head != f"{self.prefix}/alive/robot" or not label.isdigit():
            return None
        i = int(label)
        return i if i < n else None

    def node_of_token(self, key: str) -> str:
        """The node name (``robot/3``, ``base/0``, ``launcher/0``) of a liveliness key
        ``{p}/alive/{role}/{id}``."""
        return key[len(self.prefix) + len("/alive/"):]

    def owner_of(self, key: str) -> str:
        """The node that publishes on ``key`` (``robot/3``, ``base/0``, ``target/0``), or
        ``launcher`` for the launcher's keys and any other."""
        parts = key[len(self.prefix) + 1:].split("/") if key.startswith(self.prefix + "/") else [""]
        if parts[0] in ("link", "robot") and len(parts) >= 2 and parts[1].isdigit():
            return f"robot/{int(parts[1])}"
        if parts[0] in ("plan", "bs"):
            return "base/0"
        if parts[0] == "target":
            return "target/0"
        return "launcher"

    # --- subscriptions (wildcards) -----------------------------------------------------
    def links_to(self, receiver: int) -> str:
        return f"{self.prefix}/link/*/{receiver}"

    def links_from(self, sender: int) -> str:
        return f"{self.prefix}/link/{sender}/*"

    @property
    def all_robot_plans(self) -> str:
        """Every robot's served plan (a restarted base station's question)."""
        return f"{self.prefix}/robot/*/plan"

    @property
    def all_stats(self) -> str:
        return f"{self.prefix}/shell/stats/**"

    @property
    def all_target(self) -> str:
        """Every key of the target (truth and measurements)."""
        return f"{self.prefix}/target/**"

    @property
    def all_base_station(self) -> str:
        """Every key under ``bs/`` (acks and event reports)."""
        return f"{self.prefix}/bs/**"

    @property
    def all_launchers(self) -> str:
        return self.alive("launcher", "*")

    @property
    def everything(self) -> str:
        """Every key of the run."""
        return f"{self.prefix}/**"

    @property
    def all_measurements(self) -> str:
        return f"{self.prefix}/target/meas/*"

    @property
    def all_heartbeats(self) -> str:
        return f"{self.prefix}/robot/*/heartbeat"

    @property
    def all_alive(self) -> str:
        return f"{self.prefix}/alive/**"


def key_matches(keyexpr: str, key: str) -> bool:
    """Whether concrete ``key`` matches ``keyexpr`` (``*`` one chunk, ``**`` any number of chunks)."""
    pat = keyexpr.split("/")
    parts = key.split("/")

    def match(pi: int, ki: int) -> bool:
        while pi < len(pat):
            p = pat[pi]
            if p == "**":
                return any(match(pi + 1, kj) for kj in range(ki, len(parts) + 1))
            if ki >= len(parts):
                return False
            if p != "*" and p != parts[ki]:
                return False
            pi += 1
            ki += 1
        return ki == len(parts)

    return match(0, 0)


def _int_chunk(s: str) -> int | None:
    return int(s) if s.isdigit() and (s == "0" or not s.startswith("0")) else None


@functools.lru_cache(maxsize=4096)  # keys repeat (one per link and role); bounded against floods
def message_rule(key: str, prefix: str = DEFAULT_PREFIX) -> tuple[type | None, tuple[tuple[str, int | None], ...]]:
    """What belongs on ``key`` of the layout: the message type (None: a key outside the prefix or
    the layout, unchecked) and the ids the message must carry, as (field, value) pairs; a value is
    None where the key's chunk is not a label (``04``, ``x``), which no message can match."""
    if not key.startswith(prefix + "/"):
        return None, ()
    parts = key[len(prefix) + 1:].split("/")
    if parts == ["target", "truth"]:
        return Truth, ()
    if len(parts) == 3 and parts[:2] == ["target", "meas"]:
        return Measurement, (("robot", _int_chunk(parts[2])),)
    if len(parts) == 3 and parts[0] == "link":
        return Consensus, (("sender", _int_chunk(parts[1])), ("receiver", _int_chunk(parts[2])))
    if len(parts) == 3 and parts[0] == "robot" and parts[2] == "heartbeat":
        return Heartbeat, (("robot", _int_chunk(parts[1])),)
    if len(parts) == 3 and parts[0] == "robot" and parts[2] == "plan":
        return Plan, ()  # a robot's answer to "which plan do you hold?"
    if parts == ["plan"]:
        return Plan, ()
    if parts == ["bs", "ack"]:
        return EpochAck, ()
    if parts == ["bs", "event"]:
        return EventReport, ()
    if parts == ["ctl"]:
        return Control, ()
    return None, ()


def wake_key(keyexpr: str) -> str | None:
    """A key that ``keyexpr`` matches and no node publishes on: its first ``*`` or ``**`` chunk
    replaced by ``_wake`` (None if it has no wildcard)."""
    parts = keyexpr.split("/")
    for i, chunk in enumerate(parts):
        if chunk in ("*", "**"):
            return "/".join(parts[:i] + [WAKE] + parts[i + 1:])
    return None
