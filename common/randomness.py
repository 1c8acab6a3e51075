"""Named random streams derived from the scenario seed.

Every random draw of a run comes from one of these generators, each spawned from
``SeedSequence(seed)`` at a fixed index, so a run is reproducible from its configuration and one
stream's use never shifts another's (e.g. moving robots in or out of sensing range does not
change the process noise the target sees).
"""

from __future__ import annotations

import numpy as np

_STREAMS = ("process", "schedule", "deterioration", "formation", "links", "faults")
#: measurement noise has one stream per robot, spawned after the named ones
_FIRST_ROBOT = len(_STREAMS)


def stream(seed: int, name: str) -> np.random.Generator:
    idx = _STREAMS.index(name)
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(idx + 1)[idx])


def robot_stream(seed: int, robot: int) -> np.random.Generator:
    idx = _FIRST_ROBOT + robot
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(idx + 1)[idx])
