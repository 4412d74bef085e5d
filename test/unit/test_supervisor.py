"""The switching state machine: threshold, hysteresis, dwell, availability, policies."""

from __future__ import annotations

import math

import pytest

from underground_ros.core.control.supervisor import POLICIES, Decision, Mode, Supervisor, SupervisorParams
from underground_ros.core.errors import InputError

DT = 0.025
PARAMS = SupervisorParams(threshold=3.12, hysteresis=0.5, min_safety_s=1.0)


def run(supervisor: Supervisor, scores, learned_ok=True, safety_ok=True, start_s: float = 0.0) -> list[Decision]:
    """Feed one score per step (dt apart); the availability flags may be per-step lists."""
    decisions = []
    for index, score in enumerate(scores):
        learned = learned_ok[index] if isinstance(learned_ok, list) else learned_ok
        safety = safety_ok[index] if isinstance(safety_ok, list) else safety_ok
        decisions.append(supervisor.update(start_s + index * DT, score, learned, safety))
    return decisions


def test_defaults_match_the_paper_and_the_interface():
    params = SupervisorParams()
    assert params.threshold == 3.12
    assert (params.hysteresis, params.min_safety_s, params.stale_after_s) == (0.5, 1.0, 0.1)
    assert POLICIES == ("combined", "flowmppi", "mppi", "safety")
    assert (Mode.LEARNED, Mode.SAFETY, Mode.HOVER) == ("learned", "safety", "hover")
    assert Supervisor(params).mode == Mode.HOVER


def test_combined_hands_over_when_the_score_passes_the_threshold():
    supervisor = Supervisor(PARAMS, "combined")
    decisions = run(supervisor, [1.0, 2.0, 3.12, 3.2, 3.3])
    assert [d.mode for d in decisions] == ["learned", "learned", "learned", "safety", "safety"]
    assert [d.handover for d in decisions] == [False, False, False, True, False]
    assert supervisor.switches == 1 and supervisor.mode == Mode.SAFETY


def test_hysteresis_keeps_safety_until_the_score_is_well_below_the_threshold():
    supervisor = Supervisor(PARAMS, "combined")
    run(supervisor, [4.0])  # starts out of distribution: safety from the start, no handover
    # After the dwell, scores between threshold - hysteresis and threshold keep safety.
    decisions = run(supervisor, [3.0] * 80 + [2.7] * 5 + [2.6], start_s=DT)
    assert all(d.mode == Mode.SAFETY for d in decisions[:-1])
    assert decisions[-1].mode == Mode.LEARNED
    assert supervisor.switches == 1


def test_a_score_oscillating_around_the_threshold_does_not_chatter():
    supervisor = Supervisor(PARAMS, "combined")
    scores = [3.0 if index % 2 else 3.3 for index in range(400)]  # 10 s of flicker
    run(supervisor, [1.0] + scores)
    assert supervisor.switches == 1 and supervisor.mode == Mode.SAFETY


def test_safety_dwells_at_least_min_safety_s_after_a_handover():
    supervisor = Supervisor(PARAMS, "combined")
    run(supervisor, [1.0, 5.0])  # handover at t = 0.025
    steps_in_dwell = int(PARAMS.min_safety_s / DT) - 1
    decisions = run(supervisor, [0.0] * steps_in_dwell, start_s=2 * DT)
    assert all(d.mode == Mode.SAFETY for d in decisions)
    assert supervisor.update(2 * DT + PARAMS.min_safety_s, 0.0, True, True).mode == Mode.LEARNED


@pytest.mark.parametrize("bad", [None, math.nan, math.inf, -math.inf])
def test_missing_or_non_finite_score_is_out_of_distribution(bad):
    supervisor = Supervisor(PARAMS, "combined")
    decisions = run(supervisor, [1.0, bad])
    assert decisions[-1] == Decision(Mode.SAFETY, True)


def test_a_stale_learned_controller_is_dropped_for_safety_and_back():
    supervisor = Supervisor(PARAMS, "combined")
    learned_ok = [True, False, False] + [True] * 60
    decisions = run(supervisor, [1.0] * len(learned_ok), learned_ok=learned_ok)
    assert decisions[1] == Decision(Mode.SAFETY, True)  # the safety plan needs a re-plan from here
    assert decisions[3].mode == Mode.SAFETY  # dwell applies whatever the reason of the handover
    assert decisions[-1].mode == Mode.LEARNED


def test_a_stale_safety_controller_is_dropped_for_learned_even_out_of_distribution():
    supervisor = Supervisor(PARAMS, "combined")
    decisions = run(supervisor, [5.0, 5.0, 5.0], safety_ok=[True, False, True])
    assert [d.mode for d in decisions] == ["safety", "learned", "safety"]
    assert decisions[2].handover  # the learned controller flew last


def test_neither_controller_means_hover_and_handover_after_a_learned_flight():
    supervisor = Supervisor(PARAMS, "combined")
    decisions = run(supervisor, [1.0, 1.0, 5.0], learned_ok=[True, False, False], safety_ok=[True, False, True])
    assert [d.mode for d in decisions] == ["learned", "hover", "safety"]
    assert [d.handover for d in decisions] == [False, False, True]
    assert supervisor.switches == 2


@pytest.mark.parametrize("policy", ["flowmppi", "mppi"])
def test_learned_policies_ignore_the_score(policy):
    supervisor = Supervisor(PARAMS, policy)
    decisions = run(supervisor, [9.0, math.nan, None, 9.0], learned_ok=[True, True, False, True],
                    safety_ok=[True, True, True, False])
    assert [d.mode for d in decisions] == ["learned", "learned", "safety", "learned"]
    assert run(supervisor, [9.0], learned_ok=False, safety_ok=False)[0].mode == Mode.HOVER


def test_safety_policy_never_flies_the_learned_controller():
    supervisor = Supervisor(PARAMS, "safety")
    decisions = run(supervisor, [0.0, 0.0, 0.0], safety_ok=[True, False, True])
    assert [d.mode for d in decisions] == ["safety", "hover", "safety"]
    assert not any(d.handover for d in decisions)


def test_reset_forgets_the_history():
    supervisor = Supervisor(PARAMS, "combined")
    run(supervisor, [1.0, 5.0, 5.0])
    supervisor.reset()
    assert supervisor.switches == 0 and supervisor.mode == Mode.HOVER
    assert supervisor.update(0.0, 1.0, True, True) == Decision(Mode.LEARNED, False)


def test_bad_policy_and_parameters_are_refused():
    with pytest.raises(InputError, match="policy"):
        Supervisor(PARAMS, "random")
    for bad in ({"threshold": math.nan}, {"hysteresis": -0.1}, {"min_safety_s": math.inf}, {"stale_after_s": 0.0}):
        with pytest.raises(InputError):
            SupervisorParams(**bad)
