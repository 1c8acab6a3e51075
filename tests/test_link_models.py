"""Link models (issue 18, item 2): Gilbert-Elliott bursty loss and distance-dependent loss.

Oracles are closed forms: the chain's stationary loss pi_B k_bad + pi_G k_good (pi_B = p / (p + r))
and mean burst length 1 / r; the distance model's formula evaluated by hand. Every draw is
seeded; tolerances are a few binomial (or geometric) standard errors.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.errors import ConfigError
from common.scenario import config
from common.transport.linkemu import GilbertElliott, LinkEmulator, distance_loss
from common.wire.messages import Consensus

EYE = np.eye(4)


def _msg(sender: int, receiver: int = 0, k: int = 0) -> Consensus:
    return Consensus.of_arrays(0, k, 1, sender, receiver, EYE, np.zeros(4))


# --- Gilbert-Elliott ------------------------------------------------------------------------------
@pytest.mark.parametrize("p, r, k_good, k_bad", [(0.05, 0.5, 0.0, 1.0), (0.02, 0.2, 0.01, 0.7), (0.3, 0.6, 0.1, 0.9)])
def test_gilbert_elliott_long_run_loss_is_the_stationary_rate(p, r, k_good, k_bad):
    steps = 200_000
    chain = GilbertElliott(p, r, k_good, k_bad)
    rng = np.random.default_rng(11)
    lost = sum(chain.step(rng) for _ in range(steps))
    pi_b = p / (p + r)
    expected = pi_b * k_bad + (1 - pi_b) * k_good
    # the draws are correlated (bursts), so the binomial standard error is widened by the chain's
    # integrated autocorrelation: with k_good = 0, k_bad = 1 the variance factor is
    # (1 + lambda) / (1 - lambda), lambda = 1 - p - r the chain's second eigenvalue
    lam = 1 - p - r
    se = math.sqrt(expected * (1 - expected) / steps * (1 + abs(lam)) / (1 - abs(lam)))
    assert abs(lost / steps - expected) < 5 * se, (lost / steps, expected, se)


def test_gilbert_elliott_mean_burst_length_is_one_over_r():
    p, r, steps = 0.05, 0.25, 200_000
    chain = GilbertElliott(p, r, 0.0, 1.0)
    rng = np.random.default_rng(5)
    bursts, run = [], 0
    for _ in range(steps):
        if chain.step(rng):
            run += 1
        elif run:
            bursts.append(run)
            run = 0
    bursts = np.array(bursts)
    # burst lengths are geometric with mean 1 / r, standard deviation sqrt(1 - r) / r
    se = math.sqrt(1 - r) / r / math.sqrt(len(bursts))
    assert abs(bursts.mean() - 1 / r) < 5 * se, (bursts.mean(), 1 / r, se)
    # and good stretches between them geometric with mean 1 / p
    assert len(bursts) == pytest.approx(steps / (1 / p + 1 / r), rel=0.05)


def test_gilbert_elliott_state_is_per_directed_link():
    """Two senders into one receiver: each link has its own chain, stepped only by its messages."""
    scen = config.load("paper-n5", {"link": {"loss_model": "gilbert_elliott", "ge_p": 0.5, "ge_r": 0.1}})
    emu = LinkEmulator.for_robot(scen, 0)
    assert emu is not None
    for _ in range(50):
        emu.decide("k", _msg(1))
    assert set(emu.chains) == {1}
    state = emu.chains[1].bad
    for _ in range(50):
        emu.decide("k", _msg(2))
    assert set(emu.chains) == {1, 2} and emu.chains[1].bad == state  # link 2's messages leave link 1's chain
    assert emu.lost > 0


@pytest.mark.parametrize("model", ["bernoulli", "gilbert_elliott"])
def test_each_link_draws_from_its_own_generator_whatever_the_order_of_arrivals(model):
    """The n-th message on a link meets the same fate and the same jitter however the messages
    of the other links are interleaved with it (one generator per directed link), so a lockstep
    run, whose messages on each link come in round order, loses the same values every time."""
    loss = {"loss": 0.3} if model == "bernoulli" else {"loss_model": model, "ge_p": 0.2, "ge_r": 0.3}
    scen = config.load("paper-n5", {"link": {"jitter_ms": 2.0, "delay_ms": 3.0, **loss}})
    rng = np.random.default_rng(8)
    fates = []
    for order in ([1, 2, 3] * 40, [3] * 40 + [1] * 40 + [2] * 40, list(rng.permutation([1, 2, 3] * 40))):
        emu = LinkEmulator.for_robot(scen, 0)
        per_link: dict[int, list] = {1: [], 2: [], 3: []}
        for j in order:
            per_link[int(j)].append(emu.decide("k", _msg(int(j))))
        fates.append(per_link)
    assert fates[0] == fates[1] == fates[2]
    assert any(d is None for d in fates[0][1]) and any(d is not None for d in fates[0][1])
    assert fates[0][1] != fates[0][2]  # links have generators of their own, not copies of one


def test_a_links_later_draws_do_not_depend_on_the_distances_of_its_earlier_messages():
    """With the distance model, a link's distance is the receiver's dead-reckoned guess, which for
    a value that comes early may differ from run to run. Whatever it was for some messages, every
    later message on the link meets the same draws: its fate and jitter are as they would be."""
    scen = config.load("paper-n5", {"link": {"loss": 0.1, "jitter_ms": 2.0, "delay_ms": 3.0,
                                             "distance_model": "smooth", "distance_scale": 2.0}})
    far = {0, 7, 30, 31}  # the guess put the sender out of range at these epochs only

    def fates(guess_far: bool) -> list:
        emu = LinkEmulator.for_robot(scen, 0, distance=lambda j, k=None: 14.0 if guess_far and k in far else 10.5)
        return [emu.decide("k", _msg(1, k=k)) for k in range(400)]

    near, out_of_range = fates(False), fates(True)
    assert sum(d is None for d in out_of_range) > sum(d is None for d in near)  # the guess did matter there
    assert [d for k, d in enumerate(near) if k not in far] == [d for k, d in enumerate(out_of_range) if k not in far]


def test_in_memory_lockstep_with_loss_replaces_each_lost_value_once_and_is_the_same_every_time():
    """The in-memory engine emulates the scenario's loss as a robot shell does: every value its
    emulators lose is replaced by the robot's own exactly once, the run is the same run each
    time, and a perfect network gives the perfect-link run."""
    from orchestration.engine import run_in_memory

    lossy = config.load("paper-n5", {"time": {"T": 30}, "link": {"loss": 0.1}})
    a, b = run_in_memory(lossy), run_in_memory(lossy)
    missing = sum(r.stats["missing"] for r in a.robots)
    lost = dict(a.db.conn.execute("SELECT name, value FROM counters"))["link_lost"]
    assert missing == lost > 0 and missing == sum(r.stats["missing"] for r in b.robots)
    assert lost == pytest.approx(0.1 * 30 * 15 * 2 * 4, rel=0.3)  # T epochs x L rounds x 2 x 4 links of the line
    assert np.array_equal(a.db.estimates(), b.db.estimates())
    perfect = run_in_memory(config.load("paper-n5", {"time": {"T": 30}}))
    assert sum(r.stats["missing"] for r in perfect.robots) == 0
    assert "link_lost" not in dict(perfect.db.conn.execute("SELECT name, value FROM counters"))
    assert not np.array_equal(a.db.estimates(), perfect.db.estimates())  # the losses did change the run


def test_gilbert_elliott_through_the_emulator_matches_the_closed_form():
    p, r = 0.1, 0.4
    scen = config.load("paper-n5", {"link": {"loss_model": "gilbert_elliott", "ge_p": p, "ge_r": r,
                                             "ge_loss_good": 0.0, "ge_loss_bad": 1.0}})
    emu = LinkEmulator.for_robot(scen, 0)
    n = 40_000
    for _ in range(n):
        emu.decide("k", _msg(3))
    pi_b = p / (p + r)
    lam = 1 - p - r
    se = math.sqrt(pi_b * (1 - pi_b) / n * (1 + lam) / (1 - lam))
    assert abs(emu.lost / n - pi_b) < 5 * se


def test_named_link_keeps_bernoulli_loss():
    """A ``--link`` spec sets that link's Bernoulli loss; the scenario's chain applies to the others."""
    scen = config.load("paper-n5", {"link": {"loss_model": "gilbert_elliott", "ge_p": 1.0, "ge_r": 0.0001,
                                             "ge_loss_bad": 1.0}})
    emu = LinkEmulator.for_robot(scen, 0, ["0-1=0,0,0"])
    for _ in range(200):
        assert emu.decide("k", _msg(1)) == 0.0  # the named link: perfect
    lost = sum(emu.decide("k", _msg(2)) is None for _ in range(200))
    assert lost == 199  # first message in Good (k_good = 0), then Bad for ever (r tiny)


# --- distance -------------------------------------------------------------------------------------
def test_distance_loss_formula_by_hand():
    d_mc, s = 10.0, 5.0
    assert distance_loss(0.0, d_mc, s) == 0.0
    assert distance_loss(10.0, d_mc, s) == 0.0
    assert distance_loss(15.0, d_mc, s) == pytest.approx(1 - math.exp(-1), abs=1e-15)  # 0.632...
    assert distance_loss(12.5, d_mc, s) == pytest.approx(1 - math.exp(-0.25), abs=1e-15)
    assert distance_loss(20.0, d_mc, s) == pytest.approx(1 - math.exp(-4), abs=1e-15)
    assert distance_loss(10.0 + 1e-6, d_mc, s) < 1e-12  # smooth at d_mc: no step
    d = np.linspace(10, 40, 301)
    q = [distance_loss(x, d_mc, s) for x in d]
    assert np.all(np.diff(q) >= 0) and q[-1] > 0.999999


@pytest.mark.parametrize("d", [8.0, 11.0, 13.0, 16.0])
def test_distance_model_empirical_loss_matches_the_formula(d):
    """The receiver's loss on a link of length d equals the formula; the distance comes from a
    callable, as the robot shell passes TeamMotion.distance."""
    d_mc, s, n = 10.0, 4.0, 20_000
    scen = config.load("paper-n5", {"link": {"distance_model": "smooth", "distance_scale": s},
                                    "formation": {"d_mc": d_mc}})
    emu = LinkEmulator.for_robot(scen, 0, distance=lambda j, k=None: d)
    assert emu.loss_at(1) == pytest.approx(0.0 if d <= d_mc else 1 - math.exp(-(((d - d_mc) / s) ** 2)))
    lost = sum(emu.decide("k", _msg(1)) is None for _ in range(n))
    q = emu.loss_at(1)
    se = math.sqrt(max(q * (1 - q), 1e-12) / n)
    assert abs(lost / n - q) <= 5 * se
    assert emu.lost_to_distance == emu.lost == lost


def test_distance_and_bernoulli_loss_are_independent():
    """Delivered only if neither drops it: rate 1 - (1 - loss)(1 - q(d))."""
    loss, d, n = 0.2, 14.0, 40_000
    scen = config.load("paper-n5", {"link": {"loss": loss, "distance_model": "smooth", "distance_scale": 5.0}})
    emu = LinkEmulator.for_robot(scen, 0, distance=lambda j, k=None: d)
    q = 1 - math.exp(-((4.0 / 5.0) ** 2))
    expected = 1 - (1 - loss) * (1 - q)
    lost = sum(emu.decide("k", _msg(2)) is None for _ in range(n))
    se = math.sqrt(expected * (1 - expected) / n)
    assert abs(lost / n - expected) < 5 * se


def test_distance_follows_the_dead_reckoned_team():
    """TeamMotion.distance (what the robot shell hands the emulator) moves with the robots."""
    from robot_agent.motion import TeamMotion

    pose = np.array([[0.0, 0, 5], [9.0, 0, 5], [0, 30.0, 5]])
    tm = TeamMotion(0, pose, max_step=2.0, d_mc=10.0)
    scen = config.load("paper-n5", {"link": {"distance_model": "smooth", "distance_scale": 5.0}})
    emu = LinkEmulator.for_robot(scen, 0, distance=tm.distance)
    assert tm.distance(1) == pytest.approx(9.0) and emu.loss_at(1) == 0.0
    tm.set_goal(np.array([[0.0, 0, 5], [20.0, 0, 5], [0, 30.0, 5]]))
    tm.move()  # robot 1 moves 2 m away
    assert tm.distance(1) == pytest.approx(11.0)
    assert emu.loss_at(1) == pytest.approx(1 - math.exp(-((1.0 / 5.0) ** 2)))
    assert emu.loss_at(2) == pytest.approx(1 - math.exp(-16.0))


def test_a_message_is_judged_at_the_distance_of_its_own_epoch():
    """A round-0 message of epoch k + 1 can arrive before the receiver starts k + 1, and a late one
    after: each is judged on the positions of its epoch (one step ahead for an epoch not started)."""
    from robot_agent.motion import TeamMotion

    tm = TeamMotion(0, np.array([[0.0, 0, 5], [9.0, 0, 5]]), max_step=2.0, d_mc=10.0)
    tm.move(0)
    tm.set_goal(np.array([[0.0, 0, 5], [30.0, 0, 5]]))
    tm.move(1)  # robot 1 at 11 m
    assert tm.distance(1, 0) == pytest.approx(9.0)  # a late message of epoch 0
    assert tm.distance(1, 1) == pytest.approx(11.0) == tm.distance(1)
    assert tm.distance(1, 2) == pytest.approx(13.0)  # epoch 2 not started here: one step ahead
    for k in range(2, 6):
        tm.move(k)
    assert tm.distance(1, 0) == pytest.approx(tm.distance(1))  # forgotten: judged now


def test_spoofed_sender_is_at_distance_zero():
    """A sender label outside the team (the node drops it) must not raise in the transport thread."""
    from robot_agent.motion import TeamMotion

    tm = TeamMotion(0, np.array([[0.0, 0, 5], [30.0, 0, 5]]), max_step=1.0, d_mc=10.0)
    assert tm.distance(7) == 0.0 and tm.distance(-1) == 0.0 and tm.distance(1) == pytest.approx(30.0)


def test_flags_set_the_link_models():
    import argparse

    from common.scenario.flags import add_scenario_args, scenario_from_args

    p = argparse.ArgumentParser()
    add_scenario_args(p)
    args = p.parse_args(["--scenario", "paper-n5", "--loss-model", "gilbert_elliott", "--ge-p", "0.1", "--ge-r", "0.3",
                         "--distance-model", "smooth", "--distance-scale", "2.5"])
    link = scenario_from_args(args).link
    assert (link.loss_model, link.ge_p, link.ge_r, link.distance_model, link.distance_scale) == (
        "gilbert_elliott", 0.1, 0.3, "smooth", 2.5)
    with pytest.raises(ConfigError, match="link.ge_r"):
        scenario_from_args(p.parse_args(["--ge-r", "0"]))


def test_a_link_named_twice_is_refused_naming_both_specs(tmp_path):
    """``--link 0-1=5 --link 1-0=50`` names one (undirected) link twice: the last spec used to win
    silently (the run got 50 ms where the user also asked for 5). Now the launcher, the engine and
    a robot's emulator refuse it, naming both specs; distinct links still each get their own."""
    import subprocess
    import sys
    from pathlib import Path

    from common.errors import UsageError
    from orchestration import preflight

    with pytest.raises(UsageError) as exc:
        preflight.check_links(["0-1=5", "1-0=50"], 6)
    assert str(exc.value).startswith("--link") and "'0-1=5'" in str(exc.value) and "'1-0=50'" in str(exc.value)
    scen = config.load("paper-n5", {"link": {"delay_ms": 1.0}})
    with pytest.raises(ValueError, match="already set by '0-1=5'"):
        LinkEmulator.for_robot(scen, 0, ["0-1=5", "0-1=5,1"])
    emu = LinkEmulator.for_robot(scen, 1, ["0-1=5", "1-2=7"])
    assert (emu.spec(0).delay_ms, emu.spec(2).delay_ms, emu.spec(3).delay_ms) == (5.0, 7.0, 1.0)
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, str(root / "run_cluster.py"), "--in-memory", "--quiet", "--T", "3",
                           "--link", "2-3=5", "--link", "3-2=50", "--out", str(tmp_path / "x")],
                          cwd=root, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert proc.stderr.strip().splitlines() == [
        "bad option: --link: link spec '3-2=50': link 2-3 is already set by '2-3=5' (a link is both directions); "
        "give each link once"]
    assert not (tmp_path / "x").exists()


def test_no_model_no_emulator_and_defaults_are_not_recorded():
    scen = config.load("paper-n5")
    assert LinkEmulator.for_robot(scen, 0) is None
    d = scen.to_dict()["link"]
    assert set(d) == {"delay_ms", "jitter_ms", "loss"}  # the record is what it was before the models
    on = scen.replace(link={"loss_model": "gilbert_elliott", "distance_model": "smooth"})
    assert on.to_dict()["link"]["loss_model"] == "gilbert_elliott"
    assert config.Scenario.from_dict(on.to_dict(), name=on.name) == on
    assert LinkEmulator.for_robot(on, 0) is not None


# --- validation -----------------------------------------------------------------------------------
@pytest.mark.parametrize("link, field", [
    ({"loss_model": "burst"}, "link.loss_model"),
    ({"loss_model": "gilbert_elliott", "ge_p": 1.5}, "link.ge_p"),
    ({"ge_p": -0.1}, "link.ge_p"),
    ({"ge_r": 0.0}, "link.ge_r"),
    ({"ge_r": 2}, "link.ge_r"),
    ({"ge_loss_good": -0.5}, "link.ge_loss_good"),
    ({"ge_loss_bad": 1.01}, "link.ge_loss_bad"),
    ({"loss_model": "gilbert_elliott", "loss": 0.1}, "link.loss"),
    ({"distance_model": "exp"}, "link.distance_model"),
    ({"distance_scale": 0.0}, "link.distance_scale"),
    ({"distance_scale": float("nan")}, "link.distance_scale"),
    ({"ge_p": "high"}, "link.ge_p"),
    ({"loss_model": 3}, "link.loss_model"),
])
def test_bad_link_model_values_name_the_field(link, field):
    with pytest.raises(ConfigError) as exc:
        config.load("paper-n5", {"link": link})
    assert field in str(exc.value)


# --- over Zenoh -----------------------------------------------------------------------------------
@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_realtime_zenoh_run_with_bursty_loss_completes_and_records_losses(tmp_path):
    pytest.importorskip("zenoh")
    from orchestration.cluster import ClusterOptions, run_cluster
    from orchestration.rundb import open_existing

    scen = config.load("paper-n5", {
        "team": {"n": 3, "L": 3}, "time": {"T": 16}, "deterioration": {"every": 8},
        "run": {"mode": "realtime", "rate_hz": 5.0, "round_timeout": 0.03},
        "link": {"loss_model": "gilbert_elliott", "ge_p": 0.2, "ge_r": 0.4, "ge_loss_bad": 1.0}})
    res = run_cluster(scen, ClusterOptions(out=tmp_path / "run"))
    assert res.ok, res.failures
    c = res.counters
    assert c["link_lost"] > 0
    db = open_existing(res.db_path)
    try:
        assert db.counters()["link_lost"] == c["link_lost"]
        est = db.estimates()
        assert est.shape[0] == 16 and not np.isnan(est).any()
    finally:
        db.conn.close()


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_realtime_zenoh_run_with_distance_model_loses_only_on_the_long_link(tmp_path):
    """A ring of 3 on a line 7.5 m apart (no formation synthesis, robots at rest): links 0-1 and
    1-2 are 7.5 m (< d_mc = 10, never lost), link 0-2 is 15 m (loss 1 - exp(-1) = 63 % each way).
    So every loss is the distance model's, and robot 1 loses nothing."""
    pytest.importorskip("zenoh")
    from orchestration.cluster import ClusterOptions, run_cluster

    scen = config.load("paper-n5", {
        "team": {"n": 3, "L": 3, "initial_graph": "ring"}, "time": {"T": 12}, "deterioration": {"every": 100},
        "formation": {"synthesize": False},
        "run": {"mode": "realtime", "rate_hz": 5.0, "round_timeout": 0.03},
        "link": {"distance_model": "smooth", "distance_scale": 5.0}})
    res = run_cluster(scen, ClusterOptions(out=tmp_path / "run"))
    assert res.ok, res.failures
    c = res.counters
    assert c["link_lost"] > 0 and c["link_lost_distance"] == c["link_lost"]
    # only the 15 m link 0-2 can lose (the others are 7.5 m <= d_mc): 2 directed links x 12 epochs
    # x 3 rounds = 72 messages, each lost with q(15) = 1 - e^-1 = 0.63 (mean 45.5, sd 4.1)
    assert 20 <= c["link_lost"] <= 2 * 12 * 3


def test_in_memory_runs_count_the_losses_to_distance_as_the_cluster_does():
    """The same triangle in lockstep in memory: every loss is on the 15 m link 0-2, and the run's
    counters say so (``link_lost_distance``), as a Zenoh run's do."""
    from orchestration.engine import run_in_memory

    scen = config.load("paper-n5", {
        "team": {"n": 3, "L": 3, "initial_graph": "ring"}, "time": {"T": 12}, "deterioration": {"every": 100},
        "formation": {"synthesize": False}, "link": {"distance_model": "smooth", "distance_scale": 5.0}})
    run = run_in_memory(scen)
    c = run.db.counters()
    run.db.close()
    assert c["link_lost"] > 0 and c["link_lost_distance"] == c["link_lost"]
    assert 20 <= c["link_lost"] <= 2 * 12 * 3  # 72 messages on link 0-2, each lost with probability 0.63


def test_decisions_are_reproducible_per_seed_and_receiver():
    scen = config.load("paper-n5", {"link": {"loss_model": "gilbert_elliott", "ge_p": 0.2, "ge_r": 0.3,
                                             "distance_model": "smooth"}})

    def fates(robot, seed=0):
        emu = LinkEmulator.for_robot(scen.replace(run={"seed": seed}), robot, distance=lambda j, k=None: 12.0)
        return [emu.decide("k", _msg(s, robot)) is None for s in (1, 2, 3, 4) * 200]

    assert fates(0) == fates(0)
    assert fates(0) != fates(0, seed=1) and fates(0) != fates(1)
