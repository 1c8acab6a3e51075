"""Base-station node logic on its own: events, plans and plan versions."""

import numpy as np
import pytest

from base_station.node import BaseStationNode
from common.scenario import config
from common.wire.keys import Keys
from common.wire.messages import EpochAck, Heartbeat, Plan

KEYS = Keys()


def heartbeat(k, i, trace_R=1.0, plan_ver=0):
    return Heartbeat(k, i, trace_R, np.eye(4), np.zeros(4), np.eye(4), np.array([7.5 * i, 0.0, 5.0]), plan_ver, True)


def scenario():
    return config.load(overrides={"team": {"n": 4}, "formation": {"synthesize": False}})


def close_epoch(node, k, traces, plan_vers=None, now=0.0):
    """Robots 0..len(traces)-1 send their heartbeats of epoch k, at ``now``."""
    out = []
    for i in range(len(traces)):
        out += node.on_message(KEYS.heartbeat(i), heartbeat(k, i, traces[i], (plan_vers or [0] * 4)[i]), now)
    return out


def test_a_deterioration_gives_one_plan_and_the_ack_names_it():
    node = BaseStationNode(scenario())
    out = close_epoch(node, 0, [1, 1, 1, 1])
    assert [type(m) for _, m in out] == [EpochAck]
    out = close_epoch(node, 1, [1, 5, 1, 1])
    plans = [m for _, m in out if isinstance(m, Plan)]
    acks = [m for _, m in out if isinstance(m, EpochAck)]
    assert len(plans) == 1 and plans[0].ver == 1 and plans[0].activate_at == 2 and plans[0].robot == 1
    assert acks == [EpochAck(1, 1)]


def test_a_forged_plan_version_in_a_heartbeat_does_not_move_the_versions():
    node = BaseStationNode(scenario())
    close_epoch(node, 0, [1, 1, 1, 1], plan_vers=[0, 2 ** 31, 0, 0])
    assert node.stats["unknown_plan_ver"] == 1
    out = close_epoch(node, 1, [1, 5, 1, 1])
    (plan,) = [m for _, m in out if isinstance(m, Plan)]
    assert plan.ver == 1


def test_a_restarted_station_learns_the_teams_version_and_never_goes_below_it():
    node = BaseStationNode(scenario(), recover=True)
    close_epoch(node, 40, [1, 1, 1, 1], plan_vers=[3, 3, 3, 3])
    out = close_epoch(node, 41, [1, 1, 9, 1], plan_vers=[3, 3, 3, 3])
    (plan,) = [m for _, m in out if isinstance(m, Plan)]
    assert plan.ver == 4


def test_a_restarted_station_does_not_take_up_a_version_no_plan_can_have():
    """A corrupt heartbeat (a fuzz fault: a member's credentials, random fields) naming 2^63 - 1 or
    2^64 - 1 during a recovery: taken up, the next plan, ack and event report could not be encoded
    or signed (int64), and the team would wait for acks that never come."""
    from common.wire import codec, signing

    for bad in (2 ** 62, 2 ** 63 - 1, 2 ** 64 - 1):
        node = BaseStationNode(scenario(), recover=True)
        close_epoch(node, 40, [1, 1, 1, 1], plan_vers=[3, bad, 3, 3])
        assert node.stats["unknown_plan_ver"] == 1
        out = close_epoch(node, 41, [1, 1, 9, 1], plan_vers=[3, 3, 3, 3])
        (plan,) = [m for _, m in out if isinstance(m, Plan)]
        assert plan.ver == 4
        for _, m in out:
            codec.encode(m)
        signing.plan_bytes(plan)


def test_a_restarted_station_reconfigures_the_survivors_of_a_death_it_never_saw():
    """Robot 3 died before the base station was restarted: the new station never sees its token,
    so it cannot see it vanish; an event must still be solved over the three robots it hears."""
    from common.maths.graphs import line_graph, metropolis_weights

    node = BaseStationNode(scenario(), recover=True)
    adj = line_graph(4)
    adj[3, :] = adj[:, 3] = False  # the repair plan the team holds: robot 3 isolated
    for i in range(3):
        node.on_liveliness(KEYS.alive("robot", i), True, 0.0)
    node.on_message(KEYS.plan, Plan(5, 30, adj, metropolis_weights(adj), None, "repair", 3, 29), 0.0)
    out = []
    for k, traces in ((40, [1, 1, 1]), (41, [4, 1, 1])):
        for i in range(3):
            out += node.on_message(KEYS.heartbeat(i), heartbeat(k, i, traces[i], 5), 0.0)
        out += node.on_tick(100.0 * (k - 39))  # the epoch deadline: robot 3 is not waited for
    (plan,) = [m for _, m in out if isinstance(m, Plan) and m.strategy == "greedy"]
    assert plan.ver == 6 and not plan.adjacency[3].any() and plan.weights[3, 3] == 1.0
    assert plan.adjacency[0, 2]  # robot 0 linked to the survivor it was not linked to (not to 3)
    assert [e.status for e in node.events] == ["optimal"]


class _Fixed:
    """A strategy of a contributor's: the same answer at every event, whatever it is."""

    name = "fixed"

    def __init__(self, answer):
        self.answer = answer

    def reconfigure(self, req):
        return self.answer(req) if callable(self.answer) else self.answer


def _answer(adjacency, weights):
    from base_station.reconfig import OPTIMAL, ReconfigResult

    return lambda req: ReconfigResult(OPTIMAL, "fixed", adjacency(req), weights(req))


def _with_edge(**fields):
    """A good answer (edge 0-2 added, Metropolis weights) but for ``fields``."""
    from base_station.reconfig import OPTIMAL, ReconfigResult
    from common.maths.graphs import metropolis_weights

    def answer(req):
        adj = np.array(req.adjacency, dtype=bool)
        adj[0, 2] = adj[2, 0] = True
        return ReconfigResult(**{"status": OPTIMAL, "strategy": "fixed", "adjacency": adj,
                                 "weights": metropolis_weights(adj), **fields})
    return answer


def _current_adjacency(req):
    return np.array(req.adjacency, dtype=bool)


@pytest.mark.parametrize("answer, why", [
    (_answer(lambda r: None, lambda r: None), "adjacency: shape (), expected (4, 4)"),
    (_answer(lambda r: np.zeros((3, 3), bool), lambda r: np.eye(3)), "adjacency: shape (3, 3), expected (4, 4)"),
    (_answer(_current_adjacency, lambda r: None), "weights: shape () is not (4, 4)"),
    (_answer(_current_adjacency, lambda r: np.eye(3)), "weights: shape (3, 3) is not (4, 4)"),
    (_answer(lambda r: np.array(r.adjacency, int) + np.eye(4, k=2, dtype=int) + np.eye(4, k=-2, dtype=int),
             lambda r: np.array(r.weights)), "adjacency: not a symmetric boolean"),
    (_answer(_current_adjacency, lambda r: np.full((4, 4), np.nan)), "weights: not finite"),
    (lambda req: (req.adjacency, req.weights), "the strategy returned a tuple, not a ReconfigResult"),
    (_with_edge(objective=None), "the strategy's objective None is not a number"),
    (_with_edge(solve_time="1 s"), "the strategy's solve_time '1 s' is not a number"),
    (_with_edge(message=None), "the strategy's message None is not a str"),
    (_with_edge(status="ok"), "the strategy's status 'ok' is not one of optimal, feasible, unchanged"),
    (_with_edge(weights=[[1.0, 0.0], [1.0]]), "the strategy's weights: not a matrix of numbers"),
    (_with_edge(weights="abc"), "the strategy's weights: not a matrix of numbers"),
    (_with_edge(weights={}), "the strategy's weights: not a matrix of numbers"),
    (_with_edge(adjacency=[[False, True], [True]]), "the strategy's adjacency: not a matrix of numbers"),
])
def test_a_strategy_answer_of_the_wrong_shape_or_type_is_an_error_event_not_a_dead_base_station(answer, why):
    """A usable answer whose matrices are not (n, n) (or no ReconfigResult at all, or one whose objective
    is None) used to raise in the base station's heartbeat handler (IndexError, broadcasting ValueError,
    TypeError, AttributeError; a message of None failed the event report's encoding): the base-station
    process died of a strategy's bug. Now the event says what was wrong and the plan stays."""
    node = BaseStationNode(scenario(), strategy=_Fixed(answer))
    close_epoch(node, 0, [1, 1, 1, 1])
    out = close_epoch(node, 1, [1, 5, 1, 1])
    assert not [m for _, m in out if isinstance(m, Plan)]
    assert [m for _, m in out if isinstance(m, EpochAck)] == [EpochAck(1, 0)]
    assert node.events[-1].status == "error" and why in node.events[-1].message
    assert node.plan.ver == 0


def test_a_strategy_answering_with_lists_gives_plans_of_arrays_and_the_next_event_is_solved():
    """Lists pass the plan's checks (they are read as arrays), but the plan kept them: the next event's
    request failed (``'list' object has no attribute 'shape'``) and so did every later one."""
    from base_station.reconfig import OPTIMAL, ReconfigResult
    from common.maths.graphs import metropolis_weights

    def add_edge_to_robot_0(req):
        adj = np.array(req.adjacency, dtype=bool)
        j = next(j for j in range(1, req.n) if not adj[0, j])
        adj[0, j] = adj[j, 0] = True
        return ReconfigResult(OPTIMAL, "fixed", adj.tolist(), metropolis_weights(adj).tolist())

    node = BaseStationNode(scenario(), strategy=_Fixed(add_edge_to_robot_0))
    close_epoch(node, 0, [1, 1, 1, 1])
    close_epoch(node, 1, [1, 5, 1, 1])
    close_epoch(node, 2, [1, 5, 9, 1])
    assert [e.status for e in node.events] == ["optimal", "optimal"]
    assert node.plan.ver == 2 and isinstance(node.plan.adjacency, np.ndarray)
    assert node.plan.adjacency[0].tolist() == [False, True, True, True]


def _team_with_robot_3_restarted(node):
    """Every robot's token seen; robot 3 dies (its token gone: a repair plan) and is restarted (its
    token back: a rejoin plan); it is live from then on, its first heartbeat still to come."""
    for i in range(4):
        node.on_liveliness(KEYS.alive("robot", i), True, 0.0)
    close_epoch(node, 0, [1, 1, 1, 1])
    node.on_liveliness(KEYS.alive("robot", 3), False, 0.1)
    node.on_liveliness(KEYS.alive("robot", 3), True, 0.2)
    assert [p.strategy for p in node.plans] == ["initial", "repair", "repair"]


def _three_heartbeats(node, k, traces, now):
    """Robots 0-2 report epoch k (robot 3's first is still to come), holding plan 2 (the rejoin)."""
    return close_epoch(node, k, traces, [2] * 3, now)


def test_a_deterioration_while_a_restarted_robot_has_not_reported_yet_is_solved_once_it_has():
    """A robot's sensor deteriorates while a restarted robot is live (its token back) but has not
    sent its first heartbeat: the event used to be an error ("only 3 of the 4 live robots'
    heartbeats: configuration kept") and was never looked at again, so the team ran on with the
    deteriorated sensor (seen in a T = 1000 run with robot/2 killed by pid). It waits for the first
    epoch with every live robot's heartbeat, and is solved there."""
    node = BaseStationNode(scenario())
    _team_with_robot_3_restarted(node)
    out = _three_heartbeats(node, 1, [1, 5, 1], 1.0)  # robot 3 not waited for (silent until heard)
    assert [m for _, m in out if isinstance(m, Plan)] == [] and [e for e in node.events if e.strategy == "greedy"] == []
    assert [type(m) for _, m in out] == [EpochAck]
    out = node.on_message(KEYS.heartbeat(3), heartbeat(2, 3, 1.0, 2), 1.1)  # its first: waited for from now on
    out += _three_heartbeats(node, 2, [1, 5, 1], 1.1)
    (plan,) = [m for _, m in out if isinstance(m, Plan)]
    assert plan.strategy == "greedy" and plan.robot == 1 and plan.ver == 3 and plan.epoch == 2
    event = node.events[-1]
    assert (event.k, event.robot, event.trace_R_before, event.trace_R_after) == (2, 1, 1.0, 5.0)
    assert event.status == "optimal" and event.message.startswith("deferred from epoch 1 (waiting for every live")


def test_a_deferred_deterioration_is_given_up_after_the_limit_or_dropped_once_it_is_gone():
    from base_station import node as station

    node = BaseStationNode(scenario())
    _team_with_robot_3_restarted(node)
    _three_heartbeats(node, 1, [1, 5, 1], 1.0)
    _three_heartbeats(node, 2, [1, 5, 1], 1.0 + station.DEFER_LIMIT - 0.1)
    assert [e.status for e in node.events if e.strategy == "greedy"] == []  # still waiting
    _three_heartbeats(node, 3, [1, 5, 1], 1.0 + station.DEFER_LIMIT)
    (event,) = [e for e in node.events if e.strategy == "greedy"]
    assert event.status == "error" and event.plan_ver == -1 and event.message == (
        "deferred from epoch 1 (waiting for every live robot's heartbeat): only 3 of the 4 live robots' "
        "heartbeats 10 s after the event: configuration kept")
    _three_heartbeats(node, 4, [1, 5, 1], 20.0)
    assert len([e for e in node.events if e.strategy == "greedy"]) == 1  # given up once, not again
    # a sensor back to what it was leaves nothing to solve: a later rise waits afresh, from its own epoch
    node = BaseStationNode(scenario())
    _team_with_robot_3_restarted(node)
    _three_heartbeats(node, 1, [1, 5, 1], 1.0)
    _three_heartbeats(node, 2, [1, 1, 1], 1.1)
    _three_heartbeats(node, 3, [1, 6, 1], 1.0 + station.DEFER_LIMIT + 1)  # deferred anew, not given up
    assert [e for e in node.events if e.strategy == "greedy"] == []
    out = node.on_message(KEYS.heartbeat(3), heartbeat(4, 3, 1.0, 2), 12.0)
    out += _three_heartbeats(node, 4, [1, 6, 1], 12.0)
    (plan,) = [m for _, m in out if isinstance(m, Plan)]
    (event,) = [e for e in node.events if e.strategy == "greedy"]
    assert (event.k, event.trace_R_before, event.trace_R_after, event.status) == (4, 1.0, 6.0, "optimal")
    assert event.message.startswith("deferred from epoch 3 ")


def test_a_deferred_deterioration_has_its_error_event_when_its_robot_is_lost_or_the_run_ends():
    """Every deterioration has an event: one that waits is an error event (at the epoch it came)
    once its own robot is lost, or when the run ends before it could be solved."""
    from common.wire.messages import Control, EventReport

    node = BaseStationNode(scenario())
    _team_with_robot_3_restarted(node)
    _three_heartbeats(node, 1, [1, 5, 1], 1.0)
    out = node.on_liveliness(KEYS.alive("robot", 1), False, 2.0)
    reports = [m for _, m in out if isinstance(m, EventReport)]
    assert [(r.k, r.robot, r.status) for r in reports] == [(1, 1, "error"), (2, 1, "robot_lost")]
    assert (reports[0].trace_R_before, reports[0].trace_R_after) == (1.0, 5.0)
    assert reports[0].message == ("deferred (waiting for every live robot's heartbeat): robot 1 is not alive: "
                                  "configuration kept")
    node = BaseStationNode(scenario())
    _team_with_robot_3_restarted(node)
    _three_heartbeats(node, 1, [1, 5, 1], 1.0)
    _three_heartbeats(node, 2, [5, 5, 1], 1.1)  # robot 0 too, while robot 3 is still to come
    out = node.on_message(KEYS.control, Control("end"), 1.2)
    assert [(m.k, m.robot, m.status) for _, m in out] == [(2, 0, "error"), (1, 1, "error")]
    assert all("the run ended before it had every live robot's heartbeat" in m.message for _, m in out)


def test_an_epoch_the_whole_team_skipped_closes_with_the_next_one_not_at_its_deadline():
    """A target frozen past its lease loses the measurements of an epoch as it thaws (its session
    cut): no robot sends a heartbeat of it, and the robots go on with the next. The base station
    waited for that epoch's deadline (lockstep_timeout, 5 s), and every later epoch closed at its
    own deadline too: 5 s behind the team to the end of the run, every plan 50-145 epochs late. A
    robot's heartbeats come in epoch order, so one of a later epoch says the missing one will
    never come."""
    node = BaseStationNode(scenario())
    close_epoch(node, 0, [1, 1, 1, 1], now=0.0)
    out = close_epoch(node, 2, [1, 5, 1, 1], now=0.1)  # epoch 1 never reached anybody
    acks = [m.k for _, m in out if isinstance(m, EpochAck)]
    plans = [m for _, m in out if isinstance(m, Plan)]
    assert acks == [1, 2] and node.closed_k == 2 and node.stats["closed_at_deadline"] == 0
    assert len(plans) == 1 and plans[0].epoch == 2 and plans[0].robot == 1
    # one robot skipped epoch 3 (its measurement lost): the epoch closes once its heartbeat of 4 is in
    for i in (0, 1, 3):
        assert node.on_message(KEYS.heartbeat(i), heartbeat(3, i, [1, 5, 1, 1][i]), 0.2) == []
    out = node.on_message(KEYS.heartbeat(2), heartbeat(4, 2), 0.3)
    assert [m.k for _, m in out if isinstance(m, EpochAck)] == [3] and node.closed_k == 3
    assert close_epoch(node, 4, [1, 5, 1, 1], now=0.3)[-1][1] == EpochAck(4, plans[0].ver)
    assert node.on_tick(10.0) == [] and node.stats["closed_at_deadline"] == 0


def test_after_an_epoch_closed_at_its_deadline_the_complete_ones_behind_it_close_at_once():
    """A robot frozen (SIGSTOP) in lockstep, its token still there: epoch 1 closes at its deadline
    without it, and the robot is not waited for again until heard from. Epochs 2 and 3, complete
    without it by then, close with it, not each at its own deadline after its first heartbeat."""
    node = BaseStationNode(scenario())
    close_epoch(node, 0, [1, 1, 1, 1], now=0.0)
    close_epoch(node, 1, [1, 1, 1], now=0.1)  # robot 3 frozen
    close_epoch(node, 2, [1, 1, 1], now=4.0)
    close_epoch(node, 3, [1, 1, 1], now=4.1)
    out = node.on_tick(5.2)
    assert [m.k for _, m in out if isinstance(m, EpochAck)] == [1, 2, 3]
    assert node.closed_k == 3 and node.stats["closed_at_deadline"] == 1


def test_a_robot_restarted_before_the_first_epoch_changes_no_plan_and_one_still_gone_is_repaired_then():
    """Robots started by hand, robot 3 killed and started again (or the router restarted) before the
    launcher's 'go': the station published a repair and a rejoin plan before the run, which reached
    the robots before the recorder listened. The team ran on plan versions the run database never
    had, and not the run of the in-memory engine. Before the first heartbeat, presence is only noted."""
    node = BaseStationNode(scenario())
    for i in range(4):
        assert node.on_liveliness(KEYS.alive("robot", i), True, 0.0) == []
    assert node.on_liveliness(KEYS.alive("robot", 3), False, 0.1) == []
    assert node.on_liveliness(KEYS.alive("robot", 3), True, 0.2) == []  # back before the run: as if never gone
    assert node.on_liveliness(KEYS.alive("robot", 2), False, 0.3) == []  # gone, and not back by the first epoch
    assert [p.ver for p in node.plans] == [0]
    out = []
    for i in (0, 1, 3):  # the first epoch's heartbeats: robot 2 sends none
        out += node.on_message(KEYS.heartbeat(i), heartbeat(0, i), 1.0)
    plans = [m for _, m in out if isinstance(m, Plan)]
    assert [(p.ver, p.strategy, p.robot) for p in plans] == [(1, "repair", 2)]
    assert not plans[0].adjacency[2].any() and plans[0].weights[2, 2] == 1.0
    assert [e.status for e in node.events] == ["robot_lost"]
    # from the first heartbeat on, a death is repaired at once, as before
    out = node.on_liveliness(KEYS.alive("robot", 1), False, 1.5)
    assert [(m.strategy, m.robot) for _, m in out if isinstance(m, Plan)] == [("repair", 1)]


def _realtime(mode: str = "realtime"):
    return config.load(overrides={"team": {"n": 4}, "formation": {"synthesize": False},
                                  "run": {"mode": mode, "rate_hz": 10.0}})


def _epochs(node, ks, robots, t0=0.0):
    """Heartbeats of ``robots`` for each epoch of ``ks``, an epoch every 0.1 s, each followed by a
    tick past its deadline; what the node put."""
    out = []
    for k in ks:
        now = t0 + 0.1 * k
        for i in robots:
            out += node.on_message(KEYS.heartbeat(i), heartbeat(k, i), now)
        out += node.on_tick(now + 0.15)
    return out


def test_a_realtime_robot_silent_while_its_token_stays_is_cut_out_of_the_plan_until_heard_again():
    """A robot frozen (SIGSTOP) in realtime: its token stays until its lease ends, and its
    neighbours kept sending it 15 values an epoch. The router's queue to it filled, and when the
    router closed its session at the lease every put of the team waited until it thawed: the whole
    team stood still from the lease to the thaw (10 s in a user's run, plans 70 epochs late). It is
    now taken out of the plan after SILENT_AFTER of epochs, and linked in again once heard."""
    from base_station.node import SILENT_AFTER

    node = BaseStationNode(_realtime())
    for i in range(4):
        node.on_liveliness(KEYS.alive("robot", i), True, 0.0)
    behind = round(SILENT_AFTER * 10.0)
    out = _epochs(node, range(0, 5), range(4))  # robot 3's last heartbeat: epoch 4
    out += _epochs(node, range(5, 4 + behind), range(3))
    assert [m for _, m in out if isinstance(m, Plan)] == []  # not yet: 19 epochs behind
    out = _epochs(node, [4 + behind], range(3))
    (cut,) = [m for _, m in out if isinstance(m, Plan)]
    assert cut.strategy == "repair" and cut.robot == 3 and not cut.adjacency[3].any() and cut.weights[3, 3] == 1.0
    assert cut.adjacency[2].any()  # its neighbour linked to the others instead
    assert [e.status for e in node.events] == ["robot_silent"]
    out = _epochs(node, range(5 + behind, 40), range(3))
    assert [m for _, m in out if isinstance(m, Plan)] == []  # cut once
    # a heartbeat it queued before it stood still, delivered as it thaws: not a return
    assert [m for _, m in node.on_message(KEYS.heartbeat(3), heartbeat(5, 3), 4.0) if isinstance(m, Plan)] == []
    out = node.on_message(KEYS.heartbeat(3), heartbeat(40, 3), 4.01)  # one of now: back in
    (back,) = [m for _, m in out if isinstance(m, Plan)]
    assert back.robot == 3 and back.adjacency[3].any() and [e.status for e in node.events][-1] == "robot_rejoined"
    out = _epochs(node, range(41, 70), range(4))
    assert [m for _, m in out if isinstance(m, Plan)] == []  # no cut again right after (its silence counted anew)


def test_a_silent_robot_whose_token_then_goes_is_lost_and_rejoins_by_its_token_without_a_second_cut():
    from base_station.node import JOIN_GRACE, SILENT_AFTER

    node = BaseStationNode(_realtime())
    for i in range(4):
        node.on_liveliness(KEYS.alive("robot", i), True, 0.0)
    _epochs(node, range(0, 5), range(4))
    _epochs(node, range(5, 60), range(3))
    lost = node.on_liveliness(KEYS.alive("robot", 3), False, 6.0)  # its lease ran out
    assert [(m.strategy, m.robot) for _, m in lost if isinstance(m, Plan)] == [("repair", 3)]
    _epochs(node, range(60, 100), range(3))
    node.on_liveliness(KEYS.alive("robot", 3), True, 10.0)  # thawed: its session back, first heartbeat to come
    wait = round((SILENT_AFTER + JOIN_GRACE) * 10.0)  # it was cut again 1 s after its rejoin, then rejoined
    # back while the team was at epoch 99: its first heartbeats are late, not silent again yet
    out = _epochs(node, range(100, 99 + wait), range(3))
    assert [m for _, m in out if isinstance(m, Plan)] == []
    assert [e.status for e in node.events] == ["robot_silent", "robot_lost", "robot_rejoined"]
    _epochs(node, [99 + wait], range(3))  # and then it is, if none came
    assert [e.status for e in node.events][-1] == "robot_silent"


def test_lockstep_cuts_no_silent_robot_out_of_the_plan():
    """In lockstep the team waits for a silent robot (run.lockstep_timeout), then not again until
    it is heard: no plan for its silence."""
    node = BaseStationNode(_realtime("lockstep"))
    for i in range(4):
        node.on_liveliness(KEYS.alive("robot", i), True, 0.0)
    out = _epochs(node, range(0, 5), range(4)) + _epochs(node, range(5, 60), range(3))
    assert [m for _, m in out if isinstance(m, Plan)] == []


def test_a_robot_silent_from_the_start_or_linked_in_by_a_restarted_station_is_cut_too():
    """The silence was counted only from a robot's heartbeats: one that never sent any (frozen
    before its first), or one a restarted station linked in again, was never cut, and the stall
    came back. A restarted station with no heartbeat yet must not date anyone's silence at -1."""
    from base_station.node import JOIN_GRACE, SILENT_AFTER
    from common.maths.graphs import line_graph, metropolis_weights

    behind = round((SILENT_AFTER + JOIN_GRACE) * 10.0)  # present, never heard: given the join's grace too
    never = BaseStationNode(_realtime())
    for i in range(4):
        never.on_liveliness(KEYS.alive("robot", i), True, 0.0)
    out = _epochs(never, range(0, behind), range(3))
    assert [m for _, m in out if isinstance(m, Plan)] == []
    out = _epochs(never, [behind], range(3))  # robot 3: token, no heartbeat ever
    assert [(m.robot, e.status) for (_, m), e in zip([o for o in out if isinstance(o[1], Plan)], never.events)] \
        == [(3, "robot_silent")]
    restarted = BaseStationNode(_realtime(), recover=True)
    adj = line_graph(4)
    adj[3, :] = adj[:, 3] = False  # the plan the team holds: robot 3 out of it
    for i in range(4):
        restarted.on_liveliness(KEYS.alive("robot", i), True, 0.0)  # before any heartbeat
    restarted.on_message(KEYS.plan, Plan(5, 30, adj, metropolis_weights(adj), None, "repair", 3, 29), 0.0)
    assert [e.status for e in restarted.events] == ["robot_rejoined"]
    out = _epochs(restarted, range(200, 205), range(4), t0=-20.0)  # all four heard: nobody cut
    assert [m for _, m in out if isinstance(m, Plan)] == []
    out = _epochs(restarted, range(205, 205 + round(SILENT_AFTER * 10.0)), range(3), t0=-20.0)  # then robot 3 stops
    assert [e.status for e in restarted.events] == ["robot_rejoined", "robot_silent"]
