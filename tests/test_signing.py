"""Signed plans (issue 14): sign and verify, the nodes that drop what does not verify, the
launcher's rights, and the keys' files."""

from __future__ import annotations

import dataclasses
import logging
import os
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from base_station.node import BaseStationNode
from common.maths import graphs
from common.scenario import config
from common.wire import codec, signing
from common.wire.keys import Keys, key_matches
from common.wire.messages import Heartbeat, Plan
from orchestration import security
from robot_agent.node import RobotNode

ROOT = Path(__file__).resolve().parents[1]
KEYS = Keys()
N = 4


def _plan(ver=1, positions=True) -> Plan:
    adj = np.asarray(graphs.ring_graph(N), dtype=bool)
    pos = np.arange(N * 3, dtype=float).reshape(N, 3) if positions else None
    return Plan(ver, 7, adj, graphs.metropolis_weights(adj), pos, "greedy", 2, 5)


@pytest.fixture(scope="module")
def signer():
    return signing.new_signer()


# --- sign and verify -------------------------------------------------------------------------------
def test_a_signed_plan_verifies_and_survives_the_codec(signer):
    plan = signer(_plan())
    assert len(plan.signature) == signing.SIGNATURE_SIZE
    assert signer.verifier()(plan)
    back = codec.decode(codec.encode(plan))
    assert back.signature == plan.signature and signer.verifier()(back)
    assert signer.verifier()(signer(_plan(positions=False)))


@pytest.mark.parametrize("field, value", [
    ("ver", 2), ("activate_at", 8), ("robot", 1), ("epoch", 6), ("strategy", "tccg"),
    ("adjacency", "flip"), ("weights", "nudge"), ("positions", "nudge"), ("positions", None),
])
def test_a_tampered_field_is_rejected(signer, field, value):
    plan = signer(_plan())
    if value == "flip":
        adj = plan.adjacency.copy()
        adj[0, 2] = adj[2, 0] = not adj[0, 2]
        value = adj
    elif value == "nudge":
        value = getattr(plan, field).copy()
        value[0, 0] += 1e-12
    assert not signer.verifier()(dataclasses.replace(plan, **{field: value}))


def test_another_key_a_missing_or_broken_signature_are_rejected(signer):
    plan = signer(_plan())
    other = signing.new_signer()
    assert not other.verifier()(plan)  # the right plan, the wrong key
    assert not signer.verifier()(other(_plan()))  # signed by somebody else
    assert not signer.verifier()(dataclasses.replace(plan, signature=b""))
    assert not signer.verifier()(dataclasses.replace(plan, signature=bytes(64)))
    flipped = bytes([plan.signature[0] ^ 1]) + plan.signature[1:]
    assert not signer.verifier()(dataclasses.replace(plan, signature=flipped))


def test_the_codec_takes_empty_or_64_byte_signatures_only(signer):
    wire = codec.to_wire(signer(_plan()))
    with pytest.raises(codec.DecodeError, match="field 'signature': 63 bytes"):
        codec.from_wire({**wire, "signature": wire["signature"][:63]})
    with pytest.raises(codec.DecodeError, match="field 'signature': expected bytes"):
        codec.from_wire({**wire, "signature": "abc"})
    with pytest.raises(codec.EncodeError, match="signature"):
        codec.encode(dataclasses.replace(_plan(), signature=b"x"))
    assert codec.decode(codec.encode(_plan())).signature == b""  # unsigned still travels


def test_keys_on_disk_private_0600_public_in_hex(tmp_path):
    path, pub = signing.make_keypair(tmp_path / "zenoh")
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert stat.S_IMODE(os.stat(tmp_path / "zenoh").st_mode) == 0o700
    s = signing.load_signer(path)
    plan = s(_plan())
    assert signing.verifier_from_hex(pub)(plan)
    assert s(_plan()).signature == plan.signature  # the same key again (a restarted base station)
    with pytest.raises(ValueError, match="--plan-key .*cannot read"):
        signing.load_signer(tmp_path / "missing.key")
    (tmp_path / "junk.key").write_text("not a key")
    with pytest.raises(ValueError, match="--plan-key .*not an unencrypted PEM"):
        signing.load_signer(tmp_path / "junk.key")
    with pytest.raises(ValueError, match="--plan-pubkey: expected 64 hex digits"):
        signing.verifier_from_hex("abcd")
    with pytest.raises(ValueError, match="--plan-pubkey: not hexadecimal"):
        signing.verifier_from_hex("z" * 64)


def test_a_bad_plan_key_on_the_command_line_is_one_line_and_exit_2(tmp_path):
    for argv, word in ([sys.executable, "-m", "base_station", "--plan-key", str(tmp_path / "none.key")], "--plan-key"),\
                      ([sys.executable, "-m", "robot_agent", "--id", "0", "--plan-pubkey", "12"], "--plan-pubkey"):
        p = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=60,
                           env={**os.environ, "PYTHONPATH": str(ROOT)})
        assert p.returncode == 2, p.stderr
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and word in lines[0] and "Traceback" not in p.stderr


# --- the nodes -------------------------------------------------------------------------------------
def _scenario(mode="lockstep"):
    return config.load(overrides={"team": {"n": N}, "formation": {"synthesize": False}, "run": {"mode": mode}})


def test_a_robot_drops_an_unsigned_or_wrongly_signed_plan_before_it_is_pending(signer, caplog):
    node = RobotNode(1, _scenario(), KEYS, verifier=signer.verifier())
    forged = [_plan(ver=888), signing.new_signer()(_plan(ver=889)), dataclasses.replace(signer(_plan(3)), epoch=9)]
    with caplog.at_level(logging.WARNING, logger="robot_agent.node"):
        for p in forged:
            assert node.on_message(KEYS.plan, p, 0.0) == []
    assert node.stats["forged_plan"] == 3
    assert node.pending_plans == {} and node.known_ver == 0 and node.latest_plan is None
    assert sum("not signed" in r.getMessage() for r in caplog.records) == 1  # logged once
    genuine = signer(_plan(ver=1))
    node.on_message(KEYS.plan, genuine, 0.0)
    assert node.known_ver == 1 and node.latest_plan is genuine and 1 in node.pending_plans
    # without a verifier (in-memory tests, --no-auth runs started elsewhere) nothing is checked
    plain = RobotNode(1, _scenario(), KEYS)
    plain.on_message(KEYS.plan, _plan(ver=888), 0.0)
    assert plain.known_ver == 888 and plain.stats["forged_plan"] == 0


def _heartbeat(k, i, trace_R=1.0):
    return Heartbeat(k, i, trace_R, np.eye(4), np.zeros(4), np.eye(4), np.array([7.5 * i, 0.0, 5.0]), 0, True)


def test_the_base_station_signs_what_it_issues_and_verifies_what_it_recovers(signer):
    verify = signer.verifier()
    node = BaseStationNode(_scenario(), KEYS, signer=signer, verifier=verify)
    assert verify(node.plan)  # the initial plan too (served to late joiners)
    out = []
    for k, traces in enumerate([[1, 1, 1, 1], [1, 5, 1, 1]]):
        for i in range(N):
            out += node.on_message(KEYS.heartbeat(i), _heartbeat(k, i, traces[i]), 0.0)
    plans = [m for _, m in out if isinstance(m, Plan)]
    assert len(plans) == 1 and verify(plans[0])
    for i in range(N):
        node.on_liveliness(KEYS.alive("robot", i), True, 0.5)
    out = node.on_liveliness(KEYS.alive("robot", 3), False, 1.0)  # a repair plan
    repair = [m for _, m in out if isinstance(m, Plan)]
    assert len(repair) == 1 and verify(repair[0])
    # a restarted station: a robot's forged answer is not adopted, a genuine one is
    fresh = BaseStationNode(_scenario(), KEYS, recover=True, signer=signer, verifier=verify)
    fresh.on_message("rt/robot/0/plan", _plan(ver=888), 0.0)
    assert fresh.plan.ver == 0 and fresh.stats["forged_plan"] == 1
    fresh.on_message("rt/robot/0/plan", repair[0], 0.0)
    assert fresh.plan.ver == repair[0].ver


def test_an_in_memory_run_signs_and_checks_every_plan():
    from orchestration.engine import run_in_memory

    s = config.load("paper-n5", {"time": {"T": 30}, "deterioration": {"mode": "list", "events": [[5, 1], [15, 3]]},
                                 "reconfig": {"strategy": "greedy"}, "formation": {"synthesize": False}})
    run = run_in_memory(s, roundtrip=True)
    issued = [p for p in run.base.plans if p.ver > 0]
    assert len(issued) == 2 and all(len(p.signature) == 64 for p in issued)
    assert all(r.plan.ver == 2 for r in run.robots) and run.db.counters()["robot_forged_plan"] == 0


# --- the launcher's rights ---------------------------------------------------------------------------
def _puts(acl: dict, user: str) -> list[str]:
    ids = [r for p in acl["policies"] for s in p["subjects"]
           for r in p["rules"] if user in next(x["usernames"] for x in acl["subjects"] if x["id"] == s)]
    return [k for r in acl["rules"] if r["id"] in ids and "put" in r["messages"] and "ingress" in r["flows"]
            for k in r["key_exprs"]]


def test_neither_launcher_nor_operator_may_put_on_plan_or_link_keys():
    acl = security.acl("rt", N)
    team_keys = [KEYS.plan, KEYS.link(0, 1), KEYS.link(3, 2), KEYS.heartbeat(1), KEYS.measurement(0), KEYS.truth]
    for user in ("launcher", "operator"):
        puts = _puts(acl, user)
        assert puts, user
        assert not [(e, k) for e in puts for k in team_keys if key_matches(e, k)], user
    assert any(key_matches(e, KEYS.control) for e in _puts(acl, "launcher"))  # 'go' still goes
    assert any(key_matches(e, KEYS.plan) for e in _puts(acl, "base-0"))


def test_junk_goes_out_with_the_owners_credentials():
    assert security.owner_of("rt", "rt/link/3/1") == "robot/3"
    assert security.owner_of("rt", "rt/robot/2/heartbeat") == "robot/2"
    assert security.owner_of("rt", "rt/plan") == "base/0"
    assert security.owner_of("rt", "rt/bs/ack") == "base/0"
    assert security.owner_of("rt", "rt/target/meas/0") == "target/0"
    assert security.owner_of("rt", "rt/ctl") == "launcher"
    acl = security.acl("rt", N)
    from orchestration import garbage

    for key, _ in garbage.payloads(KEYS, N):
        owner = security.owner_of("rt", key)
        user = security.user_of(owner)
        assert any(key_matches(e, key) for e in _puts(acl, user)), (key, owner)
