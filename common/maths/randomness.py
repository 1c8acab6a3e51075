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


def robot_streams(seed: int, n: int) -> list[np.random.Generator]:
    """The measurement-noise streams of robots 0..n-1: one spawn of the seed's children (a child
    is the same whatever the spawn's length, so robot i's stream never depends on n)."""
    children = np.random.SeedSequence(seed).spawn(_FIRST_ROBOT + n)[_FIRST_ROBOT:]
    return [np.random.default_rng(child) for child in children]


# --- Gaussian draws ------------------------------------------------------------------------------
_FACTORS: dict[tuple[tuple[int, ...], bytes], np.ndarray] = {}
_MAX_FACTORS = 256  # a run has Q and one R per robot, R changing only at deterioration events


def _factor(cov: np.ndarray) -> np.ndarray:
    """``u sqrt(s)`` of the SVD ``cov = u diag(s) vh``, cached by the matrix's bytes."""
    key = (cov.shape, cov.tobytes())
    f = _FACTORS.get(key)
    if f is None:
        u, s, _ = np.linalg.svd(cov)
        f = (u * np.sqrt(s)).T
        if len(_FACTORS) >= _MAX_FACTORS:
            _FACTORS.clear()
        _FACTORS[key] = f
    return f


def gaussian(rng: np.random.Generator, cov: np.ndarray) -> np.ndarray:
    """A draw of N(0, cov): bit for bit what ``rng.multivariate_normal(zeros, cov)`` returns (the
    same standard normals times the same SVD factor), and the same use of the stream, without
    its SVD and positive-semidefiniteness check on every call (40 us -> 3 us for a 4 x 4 cov)."""
    cov = np.asarray(cov, dtype=float)
    d = cov.shape[0]
    # numpy computes mean + x @ factor; adding the zero mean is kept (it turns -0.0 into 0.0)
    return (np.zeros(d) + rng.standard_normal((1, d)) @ _factor(cov)).reshape(d)
