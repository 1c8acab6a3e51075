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
=========================================  ==============  ==========================
"""

from __future__ import annotations

DEFAULT_PREFIX = "rt"


class Keys:
    """Key expressions for one run prefix."""

    def __init__(self, prefix: str = DEFAULT_PREFIX):
        if not prefix or "*" in prefix or prefix.startswith("/") or prefix.endswith("/"):
            raise ValueError(f"key prefix {prefix!r}: must be a non-empty relative key without wildcards")
        self.prefix = prefix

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

    def robot_of_token(self, key: str, n: int) -> int | None:
        """The robot label of a liveliness key ``{p}/alive/robot/{i}``, None for any other key or
        a label outside the team of n."""
        head, _, label = key.rpartition("/")
        if head != f"{self.prefix}/alive/robot" or not label.isdigit():
            return None
        i = int(label)
        return i if i < n else None

    # --- subscriptions (wildcards) -----------------------------------------------------
    def links_to(self, receiver: int) -> str:
        return f"{self.prefix}/link/*/{receiver}"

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
