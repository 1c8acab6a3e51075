"""Where the whole team is, dead-reckoned by one tracker.

Every robot applies the same motion law to the whole team (same plans, same epochs, same
speed): each epoch, every teammate moves straight toward its goal, at most
``formation.max_speed * dt``. So a robot knows where every teammate is without a message. A plan
without positions keeps the current goal (robots at rest stay where they are; robots still on
their way to a feasible formation finish the trip instead of stopping half-way).

With ``formation.refuse_long_links`` a link longer than d_mc at this epoch carries nothing (a
model of the radio range): both ends see the same distance, so neither sends nor waits.
"""

from __future__ import annotations

import numpy as np


class TeamMotion:
    def __init__(self, robot_id: int, team_pose: np.ndarray, max_step: float, d_mc: float,
                 refuse_long_links: bool = False):
        self.id = robot_id
        self.team_pose = np.array(team_pose, dtype=float)  # (n, 3): every teammate
        self.pose = self.team_pose[robot_id].copy()
        self.team_goal: np.ndarray | None = None  # (n, 3) the planned positions being approached
        self.max_step = max_step  # metres per epoch
        self.d_mc = d_mc
        self.refuse_long_links = refuse_long_links
        self._at: dict[int, np.ndarray] = {}  # epoch -> team_pose, the last three epochs started
        self._latest: int | None = None

    def set_goal(self, positions: np.ndarray) -> None:
        self.team_goal = np.array(positions, dtype=float)

    def move(self, k: int | None = None) -> None:
        """One epoch's motion of every teammate: straight toward its goal, at most ``max_step``;
        ``k``: the epoch it starts (the poses are kept a few epochs for :meth:`distance`)."""
        if self.team_goal is not None:
            self.team_pose = _step(self.team_pose, self.team_goal, self.max_step)
            self.pose = self.team_pose[self.id].copy()
        if k is not None:
            self._at[k] = self.team_pose
            for old in [e for e in self._at if e < k - 2]:
                del self._at[old]
            self._latest = k

    def distance(self, j: int, k: int | None = None) -> float:
        """Metres between this robot and teammate ``j`` (dead-reckoned) at epoch ``k``, the epoch of
        the message being judged (default: the epoch in progress); the link emulator's distance
        model reads it (:mod:`common.transport.linkemu`). A message of an epoch this robot has not
        started yet (it may come first) is judged one step ahead. Reads snapshots only (``move``
        replaces them whole), so safe to call from a transport thread. A label outside the team
        (a spoofed sender, which the node drops) is at distance 0."""
        pose = self.team_pose if k is None else self._at.get(k)
        if pose is None:
            latest = self._latest
            pose = self.team_pose if latest is None or k < latest or self.team_goal is None else \
                _step(self.team_pose, self.team_goal, self.max_step)
        if not 0 <= j < len(pose):
            return 0.0
        return float(np.linalg.norm(pose[j] - pose[self.id]))

    def in_range(self, neighbours: list[int]) -> list[int]:
        """The neighbours whose link carries messages at this epoch (all unless long links are refused)."""
        if not self.refuse_long_links:
            return neighbours
        here = self.team_pose[self.id]
        return [j for j in neighbours if float(np.linalg.norm(self.team_pose[j] - here)) <= self.d_mc]


def _step(pose: np.ndarray, goal: np.ndarray, max_step: float) -> np.ndarray:
    """(n, 3) every robot moved straight toward its goal by at most ``max_step``."""
    gap = goal - pose
    dist = np.linalg.norm(gap, axis=1)
    arrived = dist <= max_step
    frac = np.where(arrived, 1.0, max_step / np.where(arrived, 1.0, dist))
    return np.where(arrived[:, None], goal, pose + gap * frac[:, None])
