"""FlowMPPI and the combined controller, with small untrained networks in a small room."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from underground_ros.core.control.costs import CostParams
from underground_ros.core.control.flow_mppi import FlowMppiBatch, FlowMppiController, FlowMppiParams
from underground_ros.core.control.learned import CombinedController, CombinedSettings
from underground_ros.core.control.supervisor import Supervisor, SupervisorParams
from underground_ros.core.evaluation.episode import EpisodeRules, Outcome, fly_episode
from underground_ros.core.learning.flows import ContextPriorParams, ControlFlowParams
from underground_ros.core.learning.models import (
    LearnedModels,
    OodNormalization,
    architecture_of,
    build_modules,
)
from underground_ros.core.learning.ood import OodMonitor
from underground_ros.core.learning.vae import VaeParams
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.mapping.voxels import VoxelGrid
from underground_ros.core.params import QuadrotorParams, load_params
from underground_ros.core.paths import CONFIG_DIR
from underground_ros.core.vehicle import dynamics

QUAD = QuadrotorParams()
COST = load_params(CostParams, "cost", CONFIG_DIR / "mppi.yaml")


@pytest.fixture(scope="module")
def room() -> SignedDistanceField:
    occupied = np.ones((60, 60, 60), dtype=bool)
    occupied[5:55, 5:55, 5:55] = False
    return SignedDistanceField.from_grid(VoxelGrid(occupied, np.full(3, -5.9), 0.2))


@pytest.fixture(scope="module")
def models() -> LearnedModels:
    architecture = architecture_of(
        VaeParams(hidden_sizes=(32,), latent_size=8),
        ControlFlowParams(horizon=30, transforms=2, hidden_sizes=(32,), context_size=32, embedding_hidden=32, embedding_size=8),
        ContextPriorParams(features=20, transforms=2, hidden_sizes=(16,)),
    )
    torch.manual_seed(0)
    modules = build_modules(architecture, QUAD)
    for module in modules.values():
        module.eval().requires_grad_(False)
    return LearnedModels(modules["vae"], modules["control_flow"], modules["ood_prior"], OodNormalization.fit(*np.random.default_rng(0).normal(size=(2, 2000))), {})


def _controller(room, models, seed=0, samples=256):
    return FlowMppiController(room, QUAD, FlowMppiParams(samples=samples), COST, models, torch.Generator().manual_seed(seed))


def test_commands_are_bounded_and_repeatable_for_a_seed(room, models):
    state = dynamics.hover_state([0.0, 0.0, 0.0])
    goal = np.array([2.0, 0.0, 0.0])
    runs = []
    for _ in range(2):
        controller = _controller(room, models, seed=3)
        controller.reset(state, goal)
        runs.append(np.array([controller.command(0.025 * i, state) for i in range(3)]))
    assert np.array_equal(runs[0], runs[1])
    assert np.all(runs[0] >= QUAD.u_min) and np.all(runs[0] <= QUAD.u_max)
    other = _controller(room, models, seed=4)
    other.reset(state, goal)
    assert not np.array_equal(other.command(0.0, state), runs[0][0])


def test_even_an_untrained_flow_steers_towards_the_goal(room, models):
    controller = _controller(room, models)
    result = fly_episode(controller, np.zeros(3), np.array([2.0, 0.0, 0.0]), room, QUAD, EpisodeRules(time_limit_s=6.0))
    assert not result.collision
    assert np.linalg.norm(result.states[-1, :3] - [2.0, 0.0, 0.0]) < 1.0
    assert set(result.modes) == {"flowmppi"}


def _scrambled(models: LearnedModels) -> LearnedModels:
    """The fixture's models with every control-flow weight perturbed: a flow that mixes time steps, as a trained one does."""
    flow = type(models.control_flow)(models.control_flow.params, QUAD.u_min, QUAD.u_max, QUAD.hover_command)
    flow.load_state_dict(models.control_flow.state_dict())
    generator = torch.Generator().manual_seed(11)
    with torch.no_grad():
        for parameter in flow.parameters():
            parameter.add_(0.3 * torch.randn(parameter.shape, generator=generator))
    flow.eval().requires_grad_(False)
    return dataclasses.replace(models, control_flow=flow)


@pytest.mark.parametrize("proposal_fraction", [0.0, 0.5])
def test_the_warm_start_is_the_last_weighted_sequence_shifted_even_through_a_mixing_flow(room, models, proposal_fraction):
    scrambled = _scrambled(models)
    params = FlowMppiParams(samples=64, proposal_fraction=proposal_fraction, sampling_dtype="float32")
    controller = FlowMppiController(room, QUAD, params, COST, scrambled, torch.Generator().manual_seed(2))
    seen = []
    weigh = controller.weigh
    controller.weigh = lambda state, samples: (seen.append(samples.clone()), weigh(state, samples))[1]
    state = dynamics.hover_state([0.0, 0.0, 0.0])
    controller.reset(state, np.array([2.0, 0.0, 0.0]))
    controller.command(0.0, state)
    first = controller.last_sequence
    controller.command(0.025, dynamics.step(state, first[0], QUAD))
    expected = np.vstack((first[1:], np.full((1, 4), QUAD.hover_command)))
    np.testing.assert_allclose(seen[1][0].numpy(), expected, atol=2e-4)


def test_the_weighted_sequence_of_equal_samples_about_hover_does_not_sag(room, models):
    """Averaging in flow coordinates: a step whose samples all cost the same returns hover, not below it."""
    controller = _controller(room, models)
    controller.rollout_cost = lambda state, samples, goal: np.zeros(len(samples))
    state = dynamics.hover_state([0.0, 0.0, 0.0])
    controller.reset(state, np.zeros(3))
    params = dataclasses.replace(controller.params, samples=4096, proposal_fraction=0.0)
    controller.params = params
    commands = np.array([controller.command(0.025 * i, state) for i in range(20)])
    assert abs(commands.mean() - QUAD.hover_command) < 0.05


def _batch_commands(room, models, starts, goals, steps, seed=5):
    """Fly ``starts`` (B, 12) towards ``goals`` (B, 3) together for ``steps`` steps; commands (steps, B, 4)."""
    controller = _controller(room, models)  # for its encoder and rollout cost
    params = FlowMppiParams(samples=64, sampling_dtype="float32")
    batch = FlowMppiBatch(models.control_flow, params, controller.rollout_cost, goals, torch.Generator().manual_seed(seed))
    states, rows, flown = np.array(starts, dtype=np.float64), np.arange(len(starts)), []
    for _ in range(steps):
        latents = torch.stack([controller.encode(state[0:3]) for state in states])
        commands = batch.commands(rows, states, latents)
        flown.append(commands)
        states = dynamics.step(states, commands, QUAD)
    return np.array(flown)


@pytest.mark.parametrize("goal", [[2.0, 1.0, -0.5], [0.8, -0.2, -0.3]], ids=["far", "within-warm-only-radius"])
def test_a_batch_of_one_flight_flies_as_the_controller_does(room, models, goal):
    """FlowMppiBatch (training's episodes) is FlowMPPI's step: with one flight and the same seed,
    the same commands as FlowMppiController in float32, near the goal (no flow samples) too."""
    start, goal = dynamics.hover_state([0.5, -0.5, 0.0]), np.array(goal)
    controller = FlowMppiController(room, QUAD, FlowMppiParams(samples=64, sampling_dtype="float32"), COST, models,
                                    torch.Generator().manual_seed(5))
    controller.reset(start, goal)
    state, expected = start, []
    for index in range(6):
        expected.append(controller.command(0.025 * index, state))
        state = dynamics.step(state, expected[-1], QUAD)
    flown = _batch_commands(room, models, start[None], goal[None], 6)
    np.testing.assert_allclose(flown[:, 0], np.array(expected), rtol=0, atol=1e-5)


class _LeaningSampler:
    """A proposal that leans: every sample's commands sit above hover (logits + 1), as a flow
    trained on climbing contexts may propose at a hover."""

    def sample(self, noise: torch.Tensor, embedding: torch.Tensor | None) -> torch.Tensor:
        return 0.3 * noise + 1.0


def _hover_offsets(room, models, warm_only_radius: float) -> np.ndarray:
    """Distance from the goal [m] over the last 3 s of 8 s of FlowMPPI hovering at it, leaning proposal."""
    params = FlowMppiParams(samples=256, sampling_dtype="float32", warm_only_radius=warm_only_radius)
    controller = FlowMppiController(room, QUAD, params, COST, models, torch.Generator().manual_seed(1))
    controller.sampler = _LeaningSampler()
    goal = np.array([0.0, 0.0, 0.0])
    state = dynamics.hover_state(goal)
    controller.reset(state, goal)
    offsets = []
    for index in range(320):
        state = dynamics.step(state, controller.command(0.025 * index, state), QUAD)
        offsets.append(np.linalg.norm(state[0:3] - goal))
    return np.array(offsets[200:])


def test_near_the_goal_a_leaning_proposal_does_not_hold_the_vehicle_off_it(room, models):
    """The weights are the costs' alone, so a leaning flow pulls the hover off the goal, out of
    the r/2 success radius; within warm_only_radius the samples are the warm start's and it settles."""
    tolerance = 0.5 * QUAD.radius
    assert _hover_offsets(room, models, warm_only_radius=0.0).mean() > tolerance
    held = _hover_offsets(room, models, warm_only_radius=1.0)
    assert held.max() < tolerance


def test_only_the_flights_near_their_goal_skip_the_flow():
    """propose with warm_only: those flights' rows are all about their warm start, the others' as before."""
    from underground_ros.core.control.flow_mppi import propose

    params = FlowMppiParams(samples=8, proposal_fraction=0.5, warm_std=0.5)
    noise = torch.randn((8, 3, 5), generator=torch.Generator().manual_seed(0))
    warm = torch.randn((3, 5), generator=torch.Generator().manual_seed(1))
    embedding = torch.zeros((3, 2))
    y = propose(_LeaningSampler(), params, warm, embedding, noise, torch.tensor([False, True, False]))
    plain = propose(_LeaningSampler(), params, warm, embedding, noise)
    torch.testing.assert_close(y[:, [0, 2]], plain[:, [0, 2]])
    torch.testing.assert_close(y[1:, 1], warm[1] + 0.5 * noise[1:, 1])
    torch.testing.assert_close(y[0, 1], warm[1])
    torch.testing.assert_close(plain[4:, 1], 0.3 * noise[4:, 1] + 1.0)


def test_the_flights_settling_on_their_goal_spread_less_about_the_warm_start():
    """propose with settling: those flights' warm-start rows spread settle_warm_std, the others' warm_std."""
    from underground_ros.core.control.flow_mppi import propose

    params = FlowMppiParams(samples=8, proposal_fraction=0.5, warm_std=0.5, settle_warm_std=0.2)
    noise = torch.randn((8, 3, 5), generator=torch.Generator().manual_seed(0))
    warm = torch.randn((3, 5), generator=torch.Generator().manual_seed(1))
    y = propose(_LeaningSampler(), params, warm, torch.zeros((3, 2)), noise, settling=torch.tensor([False, True, False]))
    torch.testing.assert_close(y[1:4, [0, 2]], warm[[0, 2]] + 0.5 * noise[1:4, [0, 2]])
    torch.testing.assert_close(y[1:4, 1], warm[1] + 0.2 * noise[1:4, 1])
    torch.testing.assert_close(y[4:], 0.3 * noise[4:] + 1.0)  # the flow's rows are the flow's


def test_a_flight_in_a_batch_does_not_depend_on_the_other_flights(room, models):
    """Each flight's proposal, weights and warm start are its own: changing the other flights'
    states and goals changes none of flight 0's commands (the noise is drawn in the same order)."""
    rng = np.random.default_rng(4)
    starts = np.array([dynamics.hover_state(point) for point in rng.uniform(-2.0, 2.0, (3, 3))])
    goals = rng.uniform(-2.0, 2.0, (3, 3))
    other_starts = np.array([starts[0], *[dynamics.hover_state(point) for point in rng.uniform(-2.0, 2.0, (2, 3))]])
    other_goals = np.array([goals[0], *rng.uniform(-2.0, 2.0, (2, 3))])
    first = _batch_commands(room, models, starts, goals, 5)
    second = _batch_commands(room, models, other_starts, other_goals, 5)
    np.testing.assert_array_equal(first[:, 0], second[:, 0])
    assert not np.allclose(first[:, 1:], second[:, 1:])


def test_training_flies_a_hop_together_as_one_flight_flies_it(room, models):
    """fly_hops_together (training's rounds) with one hop is fly_hop with FlowMppiController in
    float32: the same states, outcome and flow weight; with three hops each ends by the same rules."""
    from underground_ros.core.learning.training import fly_hop, fly_hops_together
    from underground_ros.core.mapping.sdf_torch import TorchSdf

    params = FlowMppiParams(samples=64, sampling_dtype="float32")
    controller = FlowMppiController(room, QUAD, params, COST, models, torch.Generator().manual_seed(7))
    start, goal = np.array([0.5, -0.5, 0.0]), np.array([1.5, 0.5, -0.3])
    states, outcome, flow_weight = fly_hop(controller, start, goal, room, QUAD, 40)
    torch_sdf = TorchSdf(room, torch.float32)
    [(together, together_outcome, together_weight)] = fly_hops_together(
        models, torch_sdf, QUAD, controller.rollout_cost, params, [(start, goal)], 40, torch.Generator().manual_seed(7))
    np.testing.assert_allclose(together, states, rtol=0, atol=1e-6)
    assert together_outcome == outcome and together_weight == pytest.approx(flow_weight, abs=1e-6)
    done = []
    tasks = [(start, goal), (np.array([-1.0, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0])), (goal, start)]
    flights = fly_hops_together(models, torch_sdf, QUAD, controller.rollout_cost, params, tasks, 40,
                                torch.Generator().manual_seed(7), lambda: done.append(1))
    assert len(done) == 3 and all(outcome != Outcome.FLYING for _, outcome, _ in flights)
    assert all(len(path) <= 41 and np.array_equal(path[0, 0:3], task[0]) for (path, _, _), task in zip(flights, tasks, strict=True))


def test_bad_proposal_settings_are_refused():
    with pytest.raises(ValueError):
        FlowMppiParams(proposal_fraction=1.5)
    with pytest.raises(ValueError):
        FlowMppiParams(warm_std=0.0)


class _FakeSafety:
    """Records what the combined controller asks of its safety controller."""

    def __init__(self):
        self.resets, self.replans, self.commands = 0, 0, 0

    def reset(self, state, goal):
        self.resets += 1

    def request_replan(self):
        self.replans += 1

    def command(self, time_s, state):
        self.commands += 1
        return dynamics.hover_control(QUAD)


def _combined(room, models, threshold, settings=None):
    monitor = OodMonitor(models, room)
    supervisor = Supervisor(dataclasses.replace(SupervisorParams(), threshold=threshold, min_safety_s=0.0, hysteresis=0.0))
    return CombinedController(_controller(room, models, samples=64), _FakeSafety(), monitor, supervisor,
                              settings or CombinedSettings())


def test_combined_flies_learned_in_distribution_and_hands_over_out_of_it(room, models):
    state = dynamics.hover_state([0.0, 0.0, 0.0])
    goal = np.array([2.0, 0.0, 0.0])
    score = OodMonitor(models, room).score(state, goal)
    inside = _combined(room, models, threshold=score + 1.0)
    inside.reset(state, goal)
    for step in range(3):
        inside.command(step * QUAD.dt, state)
    assert inside.mode == "learned" and inside.safety.commands == 0 and inside.safety.resets == 0

    outside = _combined(room, models, threshold=score - 1.0)
    outside.reset(state, goal)
    for step in range(3):
        outside.command(step * QUAD.dt, state)
    assert outside.mode == "safety" and outside.safety.commands == 3
    assert outside.safety.resets == 1  # planned once, from where the vehicle was, at the takeover
    assert outside.scores == pytest.approx([score] * 3)


def test_predictive_check_rejects_a_learned_command_heading_into_rock(room, models):
    state = dynamics.hover_state([0.0, 0.0, 4.4])  # 0.6 m above the floor (z is down)
    state[8] = 3.0  # falling at 3 m/s: every 0.5 s rollout reaches the floor
    controller = _combined(room, models, threshold=1e9, settings=CombinedSettings(predictive_check=True))
    controller.reset(state, np.array([0.0, 0.0, 0.0]))
    controller.command(0.0, state)
    assert controller.mode == "safety" and controller.safety.commands == 1


@pytest.mark.parametrize("kind", ["mppi", "flowmppi"])
def test_a_flight_with_a_fixed_seed_and_thread_count_is_reproducible(room, models, kind):
    """Two flights with the same seed and threads are the same to the bit (both sampling controllers)."""
    from underground_ros.core.control.mppi import MppiController, MppiParams

    def build():
        if kind == "mppi":
            return MppiController(room, QUAD, MppiParams(samples=256, horizon=30), COST, torch.Generator().manual_seed(7))
        return _controller(room, models, seed=7)

    threads = torch.get_num_threads()
    flights = []
    for _ in range(2):
        torch.set_num_threads(threads)
        result = fly_episode(build(), np.zeros(3), np.array([2.0, 1.0, -0.5]), room, QUAD, EpisodeRules(time_limit_s=1.0))
        flights.append(result)
    assert np.array_equal(flights[0].states, flights[1].states)
    assert np.array_equal(flights[0].controls, flights[1].controls)
    assert np.linalg.norm(flights[0].states[-1, 0:3]) > 0.3  # it flew, so the comparison covers real steps


@pytest.mark.parametrize("kind", ["mppi", "flowmppi"])
def test_a_flight_after_a_warm_up_step_flies_as_one_without_it(room, models, kind):
    """``warm_up`` (the nodes' step before they report ready) leaves no trace: the same seed gives
    the same flight to the bit, though the warm-up drew noise and moved the warm start."""
    from underground_ros.core.control.mppi import MppiController, MppiParams, warm_up_flight

    def build():
        if kind == "mppi":
            return MppiController(room, QUAD, MppiParams(samples=256, horizon=30), COST, torch.Generator().manual_seed(7))
        return _controller(room, models, seed=7)

    start, goal = warm_up_flight(room, 1.0)
    assert room.query(start[None])[0] == pytest.approx(float(room.values.max()))
    assert room.query(goal[None])[0] >= 1.0 and np.linalg.norm(goal - start) > 5.0
    flights = []
    for warm in (False, True):
        controller = build()
        if warm:
            controller.warm_up(dynamics.hover_state(start), goal)
        flights.append(fly_episode(controller, np.zeros(3), np.array([2.0, 1.0, -0.5]), room, QUAD,
                                   EpisodeRules(time_limit_s=0.5)))
    assert np.array_equal(flights[0].controls, flights[1].controls)
    assert np.linalg.norm(flights[0].states[-1, 0:3]) > 0.05  # it flew, so the comparison covers real steps


@pytest.mark.parametrize(("capabilities", "expected"), [
    ({"amx_bf16": True, "avx512_bf16": False}, torch.bfloat16),
    ({"amx_bf16": False, "avx512_bf16": True}, torch.bfloat16),
    ({"amx_bf16": False, "avx512_bf16": False}, torch.float32),
    ({}, torch.float32),
])
def test_auto_samples_in_bfloat16_only_where_the_cpu_multiplies_it_natively(monkeypatch, capabilities, expected):
    """``sampling_dtype: auto`` follows the CPU's extensions (bfloat16 is emulated, ~100x slower, without them);
    an explicit setting is kept whatever the CPU."""
    from underground_ros.core.control import flow_mppi

    monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: capabilities)
    flow_mppi.has_native_bfloat16.cache_clear()
    try:
        assert flow_mppi.resolve_sampling_dtype("auto") == expected
        assert flow_mppi.resolve_sampling_dtype("float32") == torch.float32
        assert flow_mppi.resolve_sampling_dtype("bfloat16") == torch.bfloat16
    finally:
        flow_mppi.has_native_bfloat16.cache_clear()
