"""Base-station node logic on its own: events, plans and plan versions."""

import numpy as np

from base_station.node import BaseStationNode
from common import config
from common.keys import Keys
from common.messages import EpochAck, Heartbeat, Plan

KEYS = Keys()


def heartbeat(k, i, trace_R=1.0, plan_ver=0):
    return Heartbeat(k, i, trace_R, np.eye(4), np.zeros(4), np.eye(4), np.array([7.5 * i, 0.0, 5.0]), plan_ver, True)


def scenario():
    return config.load(overrides={"team": {"n": 4}, "formation": {"synthesize": False}})


def close_epoch(node, k, traces, plan_vers=None):
    out = []
    for i in range(4):
        out += node.on_message(KEYS.heartbeat(i), heartbeat(k, i, traces[i], (plan_vers or [0] * 4)[i]), 0.0)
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
