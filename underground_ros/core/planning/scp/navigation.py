r"""The corridor part of the subproblem: each knot's sphere slots, softmax weights and slack floors.

The navigation constraints
--------------------------
With ``p_t`` the position part of ``s_t``, the corridor's spheres ``(c_v, R_v)`` and
``D_{t,v}(s) = R_v - |p_t - c_v|_2`` (the paper's ``D``: positive inside sphere v), knot ``t``
has the constraints (:mod:`~underground_ros.core.planning.scp.subproblem` has the whole
problem)::

    xi^nav_{t,j} <= D_{t,v(t,j)}(s),  i.e.  |p_t - c_{t,j}|_2 <= R_{t,j} - xi^nav_{t,j}
    sum_j w_{t,j} (xi^nav_{t,j} - D^prev_{t,j}) + (1/sigma) log sum_j exp(sigma D^prev_{t,j}) >= 0
    xi^nav_{t,j} >= l_t                                                     (floor, see below)

    w_t = softmax(sigma D^prev_t),   D^prev = D(s^prev),   sigma = navigation_sigma

``j`` runs over the ``V_local`` sphere slots of knot ``t`` (below). The first is the paper's
``xi^nav <= D(s)``: ``D`` is concave in ``s``, so it is a second-order cone. The second is the
paper's softmax linearisation of the smooth max ``smax(x) = (1/sigma) log sum_j exp(sigma x_j)``
about ``x = D^prev_t``: ``smax(D^prev_t) + w_t^T (xi^nav_t - D^prev_t) >= 0``. ``smax`` is convex,
so its linearisation is a lower bound and the constraint implies ``smax(xi^nav_t) >= 0``, hence
``max_j D_{t,j}(s) >= max_j xi^nav_{t,j} >= -log(V_local)/sigma`` (2.8 cm for V_local = 4,
sigma = 50): every knot lies in the union of its spheres, to that tolerance.

Engineering choices (not in the paper)
--------------------------------------
* Local spheres: a corridor can have hundreds of spheres and ``T x V`` cones would dominate the
  solve. Knot ``t`` uses the ``V_local`` spheres (default 4) with the largest ``D^prev_{t,v}``,
  re-selected every iteration, so the problem's shape (``T x V_local``) stays fixed and its
  data are DPP parameters. This is conservative: a knot must lie in the union of its own
  spheres. Softmax, log-sum-exp and the ``w_nav`` sum are taken over the selected slots.
* Negligible weights: a slot whose softmax weight is below ``1e-8`` (a sphere more than
  ``ln(1e8)/sigma`` = 0.37 m less deep than the knot's best one), and a padding slot when ``V <
  V_local``, gets weight exactly 0 and the knot's best sphere, so that its cone can always be
  met. The offset keeps the exact log-sum-exp, so navigation 2 changes by at most
  ``1e-8 L`` per slot.
* Slack floor: minimising ``+w_nav sum xi^nav`` as written drives every slot with a tiny or zero
  weight to minus infinity. Each slot is floored at ``l_t = min(-L, max_v D^prev_{t,v} - L)``
  with ``L = sqrt(3) r_s + ln(1e8)/sigma + 0.5`` (2.6 m for Table II). In the trust region a
  position moves at most ``sqrt(3) r_s``, so ``xi = D(s) >= l_t`` for every kept slot: the floor
  never removes a feasible trajectory, it only bounds the objective. Once every knot is inside
  the corridor ``l_t = -L`` is constant, so floored slots add a constant to ``J``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import NDArray

from underground_ros.core.params import ScpParams
from underground_ros.core.planning.corridor import sphere_signed_distance

__all__ = ["NavigationSlots", "navigation_slots", "slack_floor_depth"]

Array = NDArray[np.float64]

_WEIGHT_CUTOFF = 1e-8
"""Softmax weights below this become 0 (and their slot gets the knot's best sphere)."""


@dataclasses.dataclass(frozen=True, eq=False)
class NavigationSlots:
    """One iteration's corridor data: ``V_local`` sphere slots per knot about the previous iterate.

    Attributes:
        centers: (T, V_local, 3) sphere centre of each slot [m; solver frame].
        radii: (T, V_local) sphere radius of each slot [m].
        weights: (T, V_local) softmax weights ``w_t`` (0 for negligible and padding slots).
        offsets: (T,) ``sum_j w D^prev - lse/sigma`` [m], the right side of the linearised smax.
        floor: (T, V_local) lower bound ``l_t`` on ``xi_nav`` [m].
    """

    centers: Array
    radii: Array
    weights: Array
    offsets: Array
    floor: Array


def slack_floor_depth(scp: ScpParams) -> float:
    """``L = sqrt(3) r_s + ln(1 / 1e-8) / sigma + 0.5`` of the navigation slack floor [m]."""
    return (
        math.sqrt(3.0) * scp.state_trust_radius + math.log(1.0 / _WEIGHT_CUTOFF) / scp.navigation_sigma + 0.5
    )


def navigation_slots(
    positions: Array, centers: Array, radii: Array, local_spheres: int, sigma: float, floor_depth: float
) -> NavigationSlots:
    """Select each knot's deepest spheres about ``positions`` and linearise the smooth max there.

    Args:
        positions: (T, 3) knot positions of the previous iterate [m; solver frame].
        centers: (V, 3) corridor sphere centres [m; same frame].
        radii: (V,) corridor sphere radii [m].
        local_spheres: ``V_local`` >= 1 slots per knot.
        sigma: ``navigation_sigma`` [1/m].
        floor_depth: ``L`` of the slack floor [m] (:func:`slack_floor_depth`).

    Returns:
        The slots, ordered deepest first, with their weights, offsets and floors.
    """
    distances = sphere_signed_distance(positions, centers, radii)  # (T, V)
    knots, count = distances.shape
    take = min(local_spheres, count)
    if take < count:
        chosen = np.argpartition(-distances, take - 1, axis=1)[:, :take]
    else:
        chosen = np.tile(np.arange(count), (knots, 1))
    chosen_distance = np.take_along_axis(distances, chosen, axis=1)
    order = np.argsort(-chosen_distance, axis=1, kind="stable")
    chosen = np.take_along_axis(chosen, order, axis=1)
    chosen_distance = np.take_along_axis(chosen_distance, order, axis=1)
    best = chosen_distance[:, :1]
    # Shifted by the best distance so that exp cannot overflow.
    exponent = np.exp(sigma * (chosen_distance - best))
    total = exponent.sum(axis=1, keepdims=True)
    weights = exponent / total
    log_sum_exp = best[:, 0] + np.log(total[:, 0]) / sigma  # (1/sigma) log sum exp(sigma D)
    weights = np.where(weights < _WEIGHT_CUTOFF, 0.0, weights)
    slots = np.tile(chosen[:, :1], (1, local_spheres))
    slot_weights = np.zeros((knots, local_spheres))
    slot_distance = np.tile(best, (1, local_spheres))
    slots[:, :take] = np.where(weights > 0, chosen, chosen[:, :1])
    slot_weights[:, :take] = weights
    slot_distance[:, :take] = np.where(weights > 0, chosen_distance, best)
    nav_offsets = (slot_weights * slot_distance).sum(axis=1) - log_sum_exp
    floor = np.minimum(-floor_depth, best[:, 0] - floor_depth)
    return NavigationSlots(
        centers=centers[slots],
        radii=radii[slots],
        weights=slot_weights,
        offsets=nav_offsets,
        floor=np.tile(floor[:, None], (1, local_spheres)),
    )
