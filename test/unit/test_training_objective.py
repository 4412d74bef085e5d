"""The control flow's training objective: targets sharpen, and a flow fitted to them beats its prior."""

from __future__ import annotations

import numpy as np
import torch

from underground_ros.core.control.costs import CostParams
from underground_ros.core.control.rollout_kernel import FusedRolloutCost
from underground_ros.core.learning.flows import ControlFlow, ControlFlowParams, context_vector
from underground_ros.core.learning.patches import sample_free_positions
from underground_ros.core.learning.training import (
    ContextTargets,
    TrainingConfig,
    _sequence_costs,
    flow_evaluation,
    refine_targets,
    synthetic_contexts,
    target_likelihood_loss,
)
from underground_ros.core.mapping.sdf import SignedDistanceField, signed_distance_transform
from underground_ros.core.params import QuadrotorParams

QUAD = QuadrotorParams()


def room() -> SignedDistanceField:
    """A 12 m x 12 m x 6 m room with a pillar in the middle."""
    resolution = 0.25
    shape = (49, 49, 25)
    occupied = np.zeros(shape, dtype=bool)
    occupied[[0, -1]] = occupied[:, [0, -1]] = occupied[:, :, [0, -1]] = True
    index = np.stack(np.meshgrid(*(np.arange(n) for n in shape), indexing="ij"), axis=-1)
    occupied |= np.linalg.norm((index[..., :2] - 24) * resolution, axis=-1) < 1.0
    return SignedDistanceField(signed_distance_transform(occupied, resolution), np.zeros(3), resolution)


def setup(contexts: int, seed: int):
    field = room()
    rng = np.random.default_rng(seed)
    goals = sample_free_positions(field, 6, rng, 2 * QUAD.radius)
    states, goal_rows = synthetic_contexts(field, contexts, rng, QUAD.radius, goals)
    targets = ContextTargets(4 * 20)
    # No VAE here: the latent is zero; the flow conditions on the state and the goal.
    targets.add(torch.zeros(contexts, 128), torch.as_tensor(states, dtype=torch.float32), torch.as_tensor(goal_rows, dtype=torch.float32))
    cost = FusedRolloutCost(field, QUAD, CostParams(), detour_capacity=6)
    return field, targets, cost


CONFIG = TrainingConfig(flow_contexts_per_batch=16, flow_samples_per_context=16, target_samples=64, target_elites=8)


def test_reweighting_lowers_each_targets_cost() -> None:
    torch.manual_seed(0)
    _, targets, cost = setup(16, seed=1)
    flow = ControlFlow(ControlFlowParams(horizon=20, transforms=2, hidden_sizes=(32,)), QUAD.u_min, QUAD.u_max, QUAD.hover_command)
    generator = torch.Generator().manual_seed(0)
    rows = torch.arange(16)
    prior = flow_evaluation(flow, targets.contexts(rows), targets.states, targets.goals, cost, 64,
                            torch.Generator().manual_seed(1))["prior_cost"]
    elite_costs = [refine_targets(flow, targets, rows, cost, CONFIG, generator)["target_cost"] for _ in range(5)]
    assert all(later < earlier for earlier, later in zip(elite_costs[:-1], elite_costs[1:], strict=True))
    samples = targets.mean + targets.spread(rows, CONFIG.target_std) * torch.randn((64, 16, targets.features), generator=generator)
    assert _sequence_costs(flow, samples, targets.states, targets.goals, cost).mean() < 0.7 * prior
    assert torch.all(targets.visits == 5)
    assert torch.all(targets.spread(rows, CONFIG.target_std) == CONFIG.target_std)


def test_a_quickly_trained_flow_beats_its_prior_on_held_out_contexts() -> None:
    torch.manual_seed(0)
    _, targets, cost = setup(200, seed=2)
    _, held_out, _ = setup(32, seed=3)
    flow = ControlFlow(ControlFlowParams(horizon=20, transforms=4, hidden_sizes=(64,)), QUAD.u_min, QUAD.u_max, QUAD.hover_command)
    optimizer = torch.optim.Adam(flow.parameters(), lr=2e-3)
    generator = torch.Generator().manual_seed(0)
    held_out_rows = torch.arange(len(held_out))
    contexts = held_out.contexts(held_out_rows)

    def evaluate() -> dict[str, float]:
        return flow_evaluation(flow, contexts, held_out.states, held_out.goals, cost, 64, torch.Generator().manual_seed(5))

    before = evaluate()
    assert abs(before["flow_over_prior_cost_ratio"] - 1.0) < 0.1  # an untrained flow is near the identity
    for _ in range(150):
        rows = torch.unique(torch.randint(len(targets), (16,), generator=generator))
        refine_targets(flow, targets, rows, cost, CONFIG, generator)
        loss = target_likelihood_loss(flow, targets, rows, CONFIG, generator)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    after = evaluate()
    assert after["flow_over_prior_cost_ratio"] < 0.8
    assert after["entropy"] < before["entropy"]


def test_contexts_pair_states_with_goals_of_the_pool() -> None:
    field = room()
    rng = np.random.default_rng(4)
    pool = sample_free_positions(field, 5, rng, 2 * QUAD.radius)
    states, goals = synthetic_contexts(field, 300, rng, QUAD.radius, pool)
    assert np.all(np.isin(goals.view([("", goals.dtype)] * 3), pool.view([("", pool.dtype)] * 3)))
    assert np.all(field.query(states[:, 0:3]) >= 1.5 * QUAD.radius - 1e-9)
    vector = context_vector(torch.zeros(300, 128), torch.as_tensor(states, dtype=torch.float32), torch.as_tensor(goals, dtype=torch.float32))
    assert vector.shape == (300, 152)


def test_training_draws_are_one_stream_and_hops_are_flyable() -> None:
    """The hops train.py and fly_hops.py fly: the same for a seed, 4-12 m, to pool goals, from clear starts."""
    from underground_ros.core.learning.training import training_draws

    field = room()
    config = TrainingConfig(vae_patches=200, goal_pool=4, synthetic_contexts=50, episodes=6, hop_min_m=3.0, hop_max_m=8.0)
    first = training_draws(field, QUAD, CostParams(), config)
    second = training_draws(field, QUAD, CostParams(), config)
    assert len(first.hops) == 6
    for (start, goal), (start_again, goal_again) in zip(first.hops, second.hops, strict=True):
        assert np.array_equal(start, start_again) and np.array_equal(goal, goal_again)
        assert 3.0 <= np.linalg.norm(start - goal) <= 8.0
        assert np.any(np.all(first.goal_pool == goal, axis=1))
        assert field.query(start[None])[0] >= 2 * QUAD.radius
    assert np.array_equal(first.synthetic_states, second.synthetic_states)
    # The hops follow the synthetic contexts in the stream: another count of those moves them.
    moved = training_draws(field, QUAD, CostParams(), TrainingConfig(**{**config.__dict__, "synthetic_contexts": 51}))
    assert not np.array_equal(moved.hops[0][0], first.hops[0][0])


class _Constant:
    """A controller that always commands ``u`` (the runner's interface)."""

    def __init__(self, u: float) -> None:
        self.u = u

    def reset(self, state, goal) -> None:
        del state, goal

    def command(self, time_s, state):
        del time_s, state
        return np.full(4, self.u)


def test_fly_hop_ends_at_success_or_collision() -> None:
    from underground_ros.core.learning.training import fly_hop

    field = room()
    goal = np.array([3.0, 3.0, 3.0])
    states, outcome, flow_weight = fly_hop(_Constant(QUAD.hover_command), goal, goal, field, QUAD, 480)
    assert outcome == "succeeded" and np.isnan(flow_weight)
    hold = round(3.0 / QUAD.dt)  # success is 3 s within r / 2 of the goal, judged from the first step on
    assert hold <= len(states) - 1 <= hold + 1
    states, outcome, _ = fly_hop(_Constant(0.0), goal, goal, field, QUAD, 480)  # free fall to the floor (NED: +z)
    assert outcome == "collided" and states[-1, 2] > goal[2]
    _, outcome, _ = fly_hop(_Constant(QUAD.hover_command), goal, goal + np.array([1.0, 0.0, 0.0]), field, QUAD, 40)
    assert outcome == "timed_out"
