"""From a run's state to formation synthesis and back: what the base station and the layout call.

:class:`FormationPlanner` is the base station's formation step (Section IV.B, Fig. 2 "formation
synthesis" after "configuration generation"): given the new graph and the heartbeats of the
event's epoch f_p, it builds Problem 2 from the scenario and the team's state and solves it
with :func:`base_station.annealing.synthesize`:

* current positions: the poses in the heartbeats of f_p;
* V_{f_p} (who must keep the target within d_sen): the trackers whose heartbeat of f_p says they
  had a measurement;
* the target position: the estimate (x, y) of the tracker with the smallest Tr(P) at f_p, at the
  target's known altitude (the target moves in a plane, ``target.altitude``).

It returns the positions only when they satisfy every hard constraint; otherwise None (the plan
then carries no positions, so no infeasible formation is ever sent) and ``last_message`` says why.

:func:`initial_formation_positions` is the start formation when ``formation.initial =
"synthesized"``: Problem 2 for the initial graph, every tracker seeing the prior estimate of the
target. Every node computes it from the scenario alone (its own generator from the scenario
seed), so all of them agree on where the robots start without a message.

Pure: no transport, no clock (the solver reports its own perf_counter time).
"""

from __future__ import annotations

import logging

import numpy as np

from base_station import annealing
from base_station import formation as fm
from common.maths import randomness
from common.scenario.config import Scenario

log = logging.getLogger(__name__)


def _target_point(scenario: Scenario, xy) -> np.ndarray:
    return np.array([float(xy[0]), float(xy[1]), float(scenario.target.altitude)])


def problem_for(scenario: Scenario, adjacency: np.ndarray, target: np.ndarray, must_see: np.ndarray,
                current: np.ndarray | None, members: list[int] | None = None) -> fm.FormationProblem:
    """Problem 2 with the scenario's distances, box, sensing radii and weights.

    Parameters
    ----------
    scenario : Scenario
    adjacency : (n, n) bool array
    target : (3,) float array
    must_see : (n,) bool array
    current : (n, 3) float array or None

    Returns
    -------
    FormationProblem
    """
    f = scenario.formation
    d_sen = scenario.sensing.d_sen_vector(scenario.team.n)
    return fm.FormationProblem(
        adjacency=np.asarray(adjacency, dtype=bool), d_s=f.d_s, d_mc=f.d_mc,
        d_sen=d_sen if members is None else d_sen[members], box_min=f.box_min, box_max=f.box_max,
        target=target, must_see=must_see, current=current, w_centroid=f.w_centroid,
        w_motion=f.w_motion if current is not None else 0.0)


class FormationPlanner:
    """The base station's formation step: ``planner(adjacency, heartbeats, k) -> positions | None``.

    Attributes
    ----------
    results : list of (int, FormationResult)
        Every synthesis, with the epoch f_p it was for.
    last_message : str
        One line about the last call (feasible with its coverage, or why there are no positions).
    """

    def __init__(self, scenario: Scenario, rng: np.random.Generator | None = None):
        self.scenario = scenario
        self.n = scenario.team.n
        self.rng = rng if rng is not None else randomness.stream(scenario.run.seed, "formation")
        self.results: list[tuple[int, fm.FormationResult]] = []
        self.last_message = ""

    def __call__(self, adjacency: np.ndarray, heartbeats: dict, k: int, members: list[int] | None = None,
                 others: np.ndarray | None = None) -> np.ndarray | None:
        """Positions (n, 3) for the configuration ``adjacency`` decided at epoch ``k``, or None.

        ``members``: the live robots (default all); the formation is synthesized for them alone
        (the dead ones have no links and sense nothing), and the others keep their rows of
        ``others`` (n, 3), their last known poses."""
        f = self.scenario.formation
        ids = list(range(self.n)) if members is None else list(members)
        try:
            hbs = [heartbeats[i] for i in ids]
            poses = np.stack([np.asarray(hb.pose, dtype=float) for hb in hbs])
            must_see = np.array([bool(hb.sensed) for hb in hbs])
            best = min(range(len(ids)), key=lambda i: float(np.trace(hbs[i].P)))
            target = _target_point(self.scenario, hbs[best].x[:2])
            sub = np.asarray(adjacency, dtype=bool)[np.ix_(ids, ids)]
            problem = problem_for(self.scenario, sub, target, must_see, poses, members=ids)
        except (KeyError, ValueError) as exc:
            self.last_message = f"formation: no positions, the team state is unusable ({exc})"
            log.warning("epoch %d: %s", k, self.last_message)
            return None
        result = annealing.synthesize(problem, self.rng, steps=f.steps, max_restarts=f.max_restarts)
        self.results.append((k, result))
        if not result.feasible:
            self.last_message = f"formation infeasible, robots keep their goals: {result.message}"
            log.warning("epoch %d: %s", k, self.last_message)
            return None
        move = float(np.max(np.linalg.norm(result.positions - poses, axis=1)))
        # no wall time here: the message goes into the run record, which must not depend on the clock
        self.last_message = (f"formation feasible: coverage {result.objective:.6g}, longest move {move:.4g}, "
                             f"{result.restarts} restart(s)")
        if members is None:
            return result.positions
        full = np.array(others, dtype=float) if others is not None else np.zeros((self.n, 3))
        full[ids] = result.positions
        return full


#: initial formations by scenario (JSON): every in-memory node asks for the same one
_INITIAL: dict[str, tuple[np.ndarray | None, str]] = {}


def _initial_rng(scenario: Scenario) -> np.random.Generator:
    """A child of the scenario's "formation" stream (the planner uses the stream itself)."""
    seq = randomness.stream(scenario.run.seed, "formation").bit_generator.seed_seq
    return np.random.default_rng(seq.spawn(1)[0])


def initial_formation_positions(scenario: Scenario) -> tuple[np.ndarray | None, str]:
    """Start positions synthesized for the initial graph, every tracker seeing the prior target.

    Returns
    -------
    positions : (n, 3) float array or None
        None when no feasible formation was found (the caller falls back to the line).
    message : str
    """
    key = scenario.to_json()
    if key not in _INITIAL:
        from common.scenario.layout import initial_adjacency

        n = scenario.team.n
        f = scenario.formation
        problem = problem_for(scenario, initial_adjacency(scenario),
                              _target_point(scenario, scenario.prior.x0[:2]), np.ones(n, dtype=bool), None)
        result = annealing.synthesize(problem, _initial_rng(scenario), steps=f.steps, max_restarts=f.max_restarts)
        if len(_INITIAL) > 16:
            _INITIAL.clear()
        _INITIAL[key] = (result.positions.copy() if result.feasible else None, result.message)
    X, msg = _INITIAL[key]
    return (None if X is None else X.copy()), msg
