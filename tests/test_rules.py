"""The fusion rules as objects (common.maths.rules): round 0, read-out and fit check against the
maths they wrap, and their values laid out as the wire's Consensus.value."""

import numpy as np
import pytest

from common.maths import fusion, kalman, rules
from common.wire.messages import Consensus
from tests.conftest import random_spd

S, N = 4, 5
H = np.eye(S)


def _prediction(rng):
    return rng.standard_normal(S), random_spd(rng, S) + np.eye(S)


def test_paper_rule_starts_from_the_local_posterior_and_reads_it_back(rng):
    rule = rules.for_team("paper", S, N, H)
    x, P = _prediction(rng)
    z, R = rng.standard_normal(S), random_spd(rng, S) + 0.1 * np.eye(S)
    start = rule.start(2, x, P, z, R)
    xu, Pu = kalman.update(x, P, z, H, R)
    assert start.x.tobytes() == xu.tobytes() and start.P.tobytes() == Pu.tobytes()
    om, q = kalman.to_information(xu, Pu)
    assert start.omega0.tobytes() == om.tobytes()
    assert start.value == Consensus.of_arrays(0, 0, 0, 2, 3, om, q).value  # the wire's layout
    x2, P2 = rule.posterior(start.value)  # no rounds: the local posterior again
    np.testing.assert_allclose(x2, xu, rtol=1e-9)
    np.testing.assert_allclose(P2, Pu, rtol=1e-9)
    not_sensed = rule.start(2, x, P, None, R)
    assert not_sensed.x.tobytes() == x.tobytes() and not_sensed.P.tobytes() == P.tobytes()


@pytest.mark.parametrize("scale", fusion.SCALES)
def test_hybrid_rule_starts_from_the_prior_and_the_measurement_and_reads_out_hcmci(rng, scale):
    rule = rules.for_team("hybrid", S, N, H, scale)
    x, P = _prediction(rng)
    z, R = rng.standard_normal(S), random_spd(rng, S) + 0.1 * np.eye(S)
    start = rule.start(1, x, P, z, R)
    assert start.x is x and start.P is P  # the prediction, until the rounds end
    po, pq = kalman.to_information(x, P)
    d_om, d_q = fusion.measurement_information(z, H, R)
    ind = fusion.sensed_indicator(1, N, True)
    assert start.omega0.tobytes() == fusion.design_information(po, d_om, float(N)).tobytes()
    assert start.value == Consensus.of_arrays(0, 0, 0, 1, 2, po, pq, 0.0, d_om, d_q, ind).value
    w = fusion.measurement_scale(scale, N, ind)
    want = kalman.from_information(*fusion.hybrid_posterior((po, pq), (d_om, d_q), w))
    got = rule.posterior(start.value)
    assert got[0].tobytes() == want[0].tobytes() and got[1].tobytes() == want[1].tobytes()
    info = rule.information(start.value)
    assert info[0].tobytes() == po.tobytes() and info[1].tobytes() == pq.tobytes()
    # not sensed: the measurement part is zero, so is the indicator
    blank = rule.layout.arrays(rule.start(1, x, P, None, R).value)
    assert not blank[2].any() and not blank[3].any() and not blank[4].any()


def test_rules_fit_only_their_own_values(rng):
    paper, hybrid = rules.for_team("paper", S, N, H), rules.for_team("hybrid", S, N, H)
    x, P = _prediction(rng)
    pv, hv = paper.start(0, x, P, None, np.eye(S)).value, hybrid.start(0, x, P, None, np.eye(S)).value
    assert paper.fits(S, pv) and hybrid.fits(S, hv)
    assert not paper.fits(S, hv) and not hybrid.fits(S, pv)
    assert not paper.fits(S - 1, pv) and not hybrid.fits(S + 1, hv)
    assert not hybrid.fits(S, hv[:-1])  # an indicator of another team size
    with pytest.raises(ValueError, match="fusion rule"):
        rules.for_team("median", S, N, H)


class _ForgetsQ(rules.PaperRule):
    """A contributor's rule with a bug: its round-0 value leaves out the last entry of q."""

    name = "forgets-q"

    def start(self, i, x, P, z, R):
        st = super().start(i, x, P, z, R)
        return rules.Start(st.value[:-1], st.omega0, st.x, st.P)


def test_a_rule_whose_round_0_value_does_not_fit_its_layout_is_named_not_a_stalled_run(monkeypatch):
    """Every neighbour drops such a value (``wrong_rule``), so a lockstep run in memory waited for
    them for ever and ended as 'in-memory run stalled after 1 of 4 epochs', saying nothing of the rule."""
    from common.errors import TrackingError
    from common.scenario import config
    from orchestration.engine import run_in_memory

    monkeypatch.setattr(rules, "for_team", lambda rule, s, n, H, *a: _ForgetsQ(s, H))
    scenario = config.load("paper-n5", {"time": {"T": 4}, "formation": {"synthesize": False}})
    why = r"fusion rule 'forgets-q': its round-0 value has 19 entries, its layout 20"
    with pytest.raises(TrackingError, match=why):
        run_in_memory(scenario)
