"""``bench_speed.py --only controllers``: MPPI and FlowMPPI control steps against pytorch-mppi.

All three evaluate K x H rollouts of the same true model with the same SDF cost from hover in
chamber, towards a goal 10 m away: MPPI and FlowMPPI through the fused kernel
(:class:`FusedRolloutCost`), pytorch-mppi through the eager torch model and cost
(:class:`QuadrotorTorch`, :class:`TrajectoryCost`, float32), as a user of that library would
write them. Each figure is the median of ``--repeats`` x 10 control steps after warm-up.
FlowMPPI uses the shipped tunnels model (chamber's partner) when it is present, else untrained
networks of the same size (same cost per step), with the flow's matrix products in float32 and
in bfloat16; ``shipped`` names the one ``sampling_dtype: auto`` picks on this CPU, and
``flowmppi_step_ms`` is that one's figure. Parts of a step are timed alone: the fused
rollout-and-cost pass against the eager torch rollout and cost, and the flow's sampling pass of all K samples through the step's :class:`FlowSampler` (float32 and
bfloat16) against the flow's own coupling layers (float32, the training path) and zuko's RealNVP
of the same size. Whether bfloat16 keeps the samples' cost: the mean trajectory cost of K flow
samples in bfloat16 over that of the same noise's samples in float32, averaged over the contexts
of hover at chamber's task starts 0-19 towards their goals.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

__all__ = ["bench_controllers"]

CONTROL_PERIOD_S = 0.025


def _median_step_s(step, repeats: int) -> float:
    from underground_ros.cli.bench_speed import median_seconds

    return median_seconds(step, repeats * 10, warmup=3)


def bench_controllers(args: argparse.Namespace) -> dict[str, Any]:
    """Median control-step times [ms] and their ratios to the 25 ms period and to pytorch-mppi."""
    import torch
    import zuko
    from pytorch_mppi import MPPI as PytorchMppi

    from underground_ros.core.control.costs import CostParams, TrajectoryCost
    from underground_ros.core.control.flow_mppi import (
        FlowMppiController,
        FlowMppiParams,
        resolved_sampling_dtype_name,
    )
    from underground_ros.core.control.mppi import MppiController, MppiParams
    from underground_ros.core.control.rollout_kernel import FusedRolloutCost
    from underground_ros.core.evaluation.tasks import load_tasks
    from underground_ros.core.learning.flows import (
        ContextPriorParams,
        ControlFlowParams,
        FlowSampler,
        context_vector,
    )
    from underground_ros.core.learning.models import (
        LearnedModels,
        ModelError,
        architecture_of,
        build_modules,
        default_model_dir,
        load_models,
    )
    from underground_ros.core.learning.vae import VaeParams
    from underground_ros.core.mapping.sdf_torch import TorchSdf
    from underground_ros.core.mapping.world import load_world
    from underground_ros.core.params import QuadrotorParams, load_params
    from underground_ros.core.paths import CONFIG_DIR
    from underground_ros.core.vehicle import dynamics
    from underground_ros.core.vehicle.dynamics_torch import QuadrotorTorch

    samples, horizon = args.samples, args.horizon
    quadrotor = load_params(QuadrotorParams, "quadrotor")
    cost_params = load_params(CostParams, "cost", CONFIG_DIR / "mppi.yaml")
    world = load_world("chamber")
    field = TorchSdf(world.sdf, torch.float32)
    task = load_tasks("chamber")[0]
    state = dynamics.hover_state(task.start)
    direction = (task.goal - task.start) / np.linalg.norm(task.goal - task.start)
    goal = task.start + 10.0 * direction
    report: dict[str, Any] = {"samples": samples, "horizon": horizon, "torch_threads": torch.get_num_threads()}

    mppi = MppiController(field, quadrotor, MppiParams(samples=samples, horizon=horizon), cost_params,
                          torch.Generator().manual_seed(0))
    mppi.reset(state, goal)
    ours_s = _median_step_s(lambda: mppi.command(0.0, state), args.repeats)

    try:
        models = load_models(default_model_dir("chamber"), quadrotor)
        report["flowmppi_model"] = "models/tunnels"
    except ModelError:
        architecture = architecture_of(VaeParams(), ControlFlowParams(horizon=horizon), ContextPriorParams())
        modules = build_modules(architecture, quadrotor)
        models = LearnedModels(modules["vae"], modules["control_flow"], modules["ood_prior"], None, {})  # FlowMPPI needs no monitor
        report["flowmppi_model"] = "untrained (no shipped model)"
    step_ms: dict[str, float] = {}
    controllers: dict[str, FlowMppiController] = {}
    for precision in ("float32", "bfloat16"):
        controller = FlowMppiController(field, quadrotor, FlowMppiParams(samples=samples, sampling_dtype=precision),
                                        cost_params, models, torch.Generator().manual_seed(0))
        controller.reset(state, goal)
        step_ms[precision] = _median_step_s(lambda controller=controller: controller.command(0.0, state), args.repeats)
        controllers[precision] = controller
    # The shipped step is the one of the precision ``auto`` resolves to, timed once with it.
    shipped_dtype = resolved_sampling_dtype_name("auto")

    flow = models.control_flow
    context = torch.zeros(flow.params.context_size)
    noise = torch.randn(samples, flow.features, generator=torch.Generator().manual_seed(1))
    reference = zuko.flows.RealNVP(flow.features, flow.params.embedding_size, transforms=flow.params.transforms,
                                   hidden_features=tuple(flow.params.hidden_sizes))
    embedding = torch.zeros(flow.params.embedding_size)
    with torch.inference_mode():
        flow_embedding = flow.embedding(context)
        samplers = {precision: FlowSampler(flow.flow, dtype) for precision, dtype in
                    (("float32", torch.float32), ("bfloat16", torch.bfloat16))}
        sampler_s = {precision: _median_step_s(lambda sampler=sampler: sampler.sample(noise, flow_embedding), args.repeats)
                     for precision, sampler in samplers.items()}
        layers_s = _median_step_s(lambda: flow.sample(context, noise), args.repeats)
        zuko_s = _median_step_s(lambda: reference(embedding).transform.inv(noise), args.repeats)

    model = QuadrotorTorch(quadrotor, torch.float32)
    cost = TrajectoryCost(field, quadrotor, cost_params)
    goal_tensor = torch.as_tensor(goal, dtype=torch.float32)
    sequences = (quadrotor.hover_command + torch.randn(samples, horizon, 4, generator=torch.Generator().manual_seed(2)))
    sequences = sequences.clamp(quadrotor.u_min, quadrotor.u_max)
    fused = FusedRolloutCost(world.sdf, quadrotor, cost_params)
    state_tensor = torch.as_tensor(state, dtype=torch.float32)
    with torch.inference_mode():
        fused_s = _median_step_s(lambda: fused(state, sequences.numpy(), goal), args.repeats)
        eager_s = _median_step_s(lambda: cost(model.rollout(state_tensor, sequences)[:, 1:], sequences, goal_tensor),
                                 args.repeats)

    cost_ratios = []
    noise_generator = torch.Generator().manual_seed(3)
    with torch.inference_mode():
        for start_task in load_tasks("chamber")[:20]:
            start = dynamics.hover_state(start_task.start)
            latent = controllers["float32"].encode(start_task.start)
            start_embedding = flow.embedding(context_vector(latent, torch.as_tensor(start, dtype=torch.float32),
                                                            torch.as_tensor(start_task.goal, dtype=torch.float32)))
            start_noise = torch.randn(samples, flow.features, generator=noise_generator)
            costs = {precision: fused(start, flow.to_controls(sampler.sample(start_noise, start_embedding)).numpy(),
                                      start_task.goal) for precision, sampler in samplers.items()}
            finite = np.isfinite(costs["float32"]) & np.isfinite(costs["bfloat16"])
            cost_ratios.append(costs["bfloat16"][finite].mean() / costs["float32"][finite].mean())

    sigma = float(np.sqrt(0.25 * (quadrotor.u_max - quadrotor.u_min)))
    reference_mppi = PytorchMppi(
        lambda states, actions: model.step(states, actions),
        lambda states, actions: cost.running(states, actions, goal_tensor),
        nx=12, noise_sigma=torch.eye(4) * sigma**2, num_samples=samples, horizon=horizon, lambda_=20.0,
        u_min=torch.full((4,), quadrotor.u_min), u_max=torch.full((4,), quadrotor.u_max),
        u_init=torch.full((4,), quadrotor.hover_command), noise_mu=torch.zeros(4),
    )
    with torch.inference_mode():
        pytorch_mppi_s = _median_step_s(lambda: reference_mppi.command(state_tensor), args.repeats)

    flow_s = step_ms[shipped_dtype]
    report.update({
        "flowmppi_shipped_precision": shipped_dtype,
        "mppi_step_ms": round(ours_s * 1e3, 2),
        "flowmppi_step_ms": round(flow_s * 1e3, 2),
        "flowmppi_float32_step_ms": round(step_ms["float32"] * 1e3, 2),
        "flowmppi_bfloat16_step_ms": round(step_ms["bfloat16"] * 1e3, 2),
        "pytorch_mppi_step_ms": round(pytorch_mppi_s * 1e3, 2),
        "fused_rollout_cost_ms": round(fused_s * 1e3, 2),
        "eager_torch_rollout_cost_ms": round(eager_s * 1e3, 2),
        "flow_sampling_float32_ms": round(sampler_s["float32"] * 1e3, 2),
        "flow_sampling_bfloat16_ms": round(sampler_s["bfloat16"] * 1e3, 2),
        "flow_sampling_coupling_layers_float32_ms": round(layers_s * 1e3, 2),
        "zuko_realnvp_sampling_ms": round(zuko_s * 1e3, 2),
        "mppi_over_pytorch_mppi": round(ours_s / pytorch_mppi_s, 3),
        "mppi_over_control_period": round(ours_s / CONTROL_PERIOD_S, 3),
        "flowmppi_over_control_period": round(flow_s / CONTROL_PERIOD_S, 3),
        "flowmppi_float32_over_control_period": round(step_ms["float32"] / CONTROL_PERIOD_S, 3),
        "flowmppi_bfloat16_over_control_period": round(step_ms["bfloat16"] / CONTROL_PERIOD_S, 3),
        "fused_over_eager_rollout_cost": round(fused_s / eager_s, 3),
        "sampler_over_coupling_layers_float32": round(sampler_s["float32"] / layers_s, 3),
        "sampler_bfloat16_over_float32": round(sampler_s["bfloat16"] / sampler_s["float32"], 3),
        "zuko_over_sampler_float32": round(zuko_s / sampler_s["float32"], 2),
        "flow_sample_cost_bfloat16_over_float32": round(float(np.mean(cost_ratios)), 4),
        "flow_sample_cost_bfloat16_over_float32_range": [round(float(np.min(cost_ratios)), 4),
                                                         round(float(np.max(cost_ratios)), 4)],
    })
    return report
