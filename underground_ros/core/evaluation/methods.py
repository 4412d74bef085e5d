"""The benchmark's methods (paper names -> controller factory names) and its suites.

A method is what a table row is called; its controller comes from
:func:`underground_ros.core.control.factory.build_controller` by the factory name, so the
benchmark, ``fly.py`` and the nodes fly the same controller for the same name and seed.
"""

from __future__ import annotations

import dataclasses

from underground_ros.core.errors import InputError

__all__ = [
    "Method",
    "Suite",
    "METHODS",
    "all_methods",
    "PAPER_METHODS",
    "SUITES",
    "get_method",
    "get_suite",
    "suite_of_world",
]


@dataclasses.dataclass(frozen=True)
class Method:
    """One row of the table.

    Attributes:
        name: benchmark name (``al-ilqr``, ``mppi``, ...).
        controller: the factory name passed to ``build_controller``.
        label: how the table writes it.
        in_paper: whether Table I has a row for it.
        learned: whether its controller loads a trained model (the suite's training world's).
        samples: K of a sampling controller in place of its configured one (None: as configured).
        proposal_fraction: FlowMPPI's share of samples drawn from the flow, in place of the
            configured one (None: as configured; 0: every sample about the warm start, no flow).
    """

    name: str
    controller: str
    label: str
    in_paper: bool
    learned: bool = False
    samples: int | None = None
    proposal_fraction: float | None = None


@dataclasses.dataclass(frozen=True)
class Suite:
    """A training world and the worlds its methods are tested on (in-distribution first).

    Attributes:
        name: ``small`` or ``large``.
        trained_on: the world the learned parts were trained and tuned on.
        worlds: test worlds, the in-distribution one first (the paper's column order).
    """

    name: str
    trained_on: str
    worlds: tuple[str, ...]

    def in_distribution(self, world: str) -> bool:
        """Whether ``world`` is the suite's training world."""
        return world == self.trained_on


_METHOD_LIST = (
    Method("al-ilqr", "safety", "AL-iLQR", True),
    Method("mppi", "mppi", "MPPI", True),
    Method("flowmppi", "flowmppi", "FlowMPPI", True, learned=True),
    Method("combined", "combined", "Combined", True, learned=True),
    # Beyond the paper: the combined controller with its OOD threshold calibrated on held-out
    # in-distribution data to a stated false-alarm rate, and with a predictive check of the
    # learned command. Where the factory cannot build one (no trained model, an unknown name),
    # the benchmark reports the method as unavailable.
    Method("combined-calibrated", "combined-calibrated", "Combined, calibrated OOD threshold", False, learned=True),
    Method("combined-checked", "combined-checked", "Combined, calibrated + predictive check", False, learned=True),
    # Beyond the paper: FlowMPPI with an eighth of MPPI's samples, the test of whether the
    # learned proposal is worth its cost (it should match MPPI at K = 1024).
    Method("flowmppi-k128", "flowmppi", "FlowMPPI, K = 128", False, learned=True, samples=128),
    # Its ablation: the same controller with no sample from the flow (all about the warm start),
    # so the flow's own contribution at K = 128 is measured, not assumed.
    Method("flowmppi-k128-no-flow", "flowmppi", "FlowMPPI, K = 128, no flow samples", False, learned=True, samples=128,
           proposal_fraction=0.0),
)

METHODS: dict[str, Method] = {method.name: method for method in _METHOD_LIST}
"""Every method, by benchmark name, in table order."""

PAPER_METHODS: tuple[str, ...] = tuple(method.name for method in _METHOD_LIST if method.in_paper)
"""The four methods of Table I (the default selection)."""

SUITES: dict[str, Suite] = {
    "small": Suite("small", "block", ("block", "pillars")),
    "large": Suite("large", "tunnels", ("tunnels", "chamber")),
}
"""The paper's two pairs of worlds."""


def all_methods() -> dict[str, Method]:
    """:data:`METHODS`, then one method per installed controller plugin (its name, its label)."""
    from underground_ros.core.control.plugins import controller_plugins

    plugins = {name: Method(name, name, plugin.label or name, False) for name, plugin in controller_plugins().items()}
    return {**METHODS, **plugins}


def get_method(name: str) -> Method:
    """The method called ``name`` (a built-in one or a controller plugin's).

    Raises:
        InputError: unknown name.
    """
    methods = all_methods()
    try:
        return methods[name]
    except KeyError:
        raise InputError(f"unknown method '{name}': use one of {', '.join(methods)}") from None


def get_suite(name: str) -> list[Suite]:
    """The suites ``name`` selects (``small``, ``large`` or ``all``).

    Raises:
        InputError: unknown name.
    """
    if name == "all":
        return list(SUITES.values())
    if name not in SUITES:
        raise InputError(f"unknown suite '{name}': use small, large or all")
    return [SUITES[name]]


def suite_of_world(world: str) -> Suite:
    """The suite that tests on ``world``.

    Raises:
        InputError: the world is in no suite.
    """
    for suite in SUITES.values():
        if world in suite.worlds:
            return suite
    raise InputError(f"world '{world}' is in no benchmark suite")
