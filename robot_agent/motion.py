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

    def set_goal(self, positions: np.ndarray) -> None:
        self.team_goal = np.array(positions, dtype=float)

    def move(self) -> None:
        """One epoch's motion of every teammate: straight toward its goal, at most ``max_step``."""
        if self.team_goal is None:
            return
        gap = self.team_goal - self.team_pose
        dist = np.linalg.norm(gap, axis=1)
        arrived = dist <= self.max_step
        frac = np.where(arrived, 1.0, self.max_step / np.where(arrived, 1.0, dist))
        self.team_pose = np.where(arrived[:, None], self.team_goal, self.team_pose + gap * frac[:, None])
        self.pose = self.team_pose[self.id].copy()

    def distance(self, j: int) -> float:
        """Metres between this robot and teammate ``j`` at the epoch in progress (dead-reckoned); the
        link emulator's distance model reads it (:mod:`common.transport.linkemu`). One snapshot of
        ``team_pose`` (replaced whole by :meth:`move`), so safe to call from a transport thread. A
        label outside the team (a spoofed sender, which the node drops) is at distance 0."""
        pose = self.team_pose
        if not 0 <= j < len(pose):
            return 0.0
        return float(np.linalg.norm(pose[j] - pose[self.id]))

    def in_range(self, neighbours: list[int]) -> list[int]:
        """The neighbours whose link carries messages at this epoch (all unless long links are refused)."""
        if not self.refuse_long_links:
            return neighbours
        here = self.team_pose[self.id]
        return [j for j in neighbours if float(np.linalg.norm(self.team_pose[j] - here)) <= self.d_mc]
