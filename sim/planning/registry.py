"""Planners by name: ``make_planner("antipodal", friction_cone_deg=10)``."""

from __future__ import annotations

from dataclasses import fields, replace

from sim.physics.gripper import GripperConfig
from sim.planning.antipodal import AntipodalConfig, AntipodalPlanner
from sim.planning.base import GraspPlanner
from sim.planning.one_sided import OneSidedConfig, OneSidedPlanner

_REGISTRY: dict[str, tuple[type, type]] = {
    AntipodalPlanner.name: (AntipodalPlanner, AntipodalConfig),
    OneSidedPlanner.name: (OneSidedPlanner, OneSidedConfig),
}
PLANNERS: tuple[str, ...] = tuple(_REGISTRY)
"""Names :func:`make_planner` accepts."""


def make_planner(name: str, *, gripper: GripperConfig | None = None, **overrides) -> GraspPlanner:
    """The planner called ``name`` with its default config, ``overrides`` replacing config fields.

    Raises ``ValueError`` for an unknown name (listing :data:`PLANNERS`), an unknown config field
    (listing the valid ones) or an invalid value.
    """
    if name not in _REGISTRY:
        raise ValueError(f"unknown planner {name!r}; choose one of {', '.join(PLANNERS)}")
    planner_cls, config_cls = _REGISTRY[name]
    valid = {f.name for f in fields(config_cls)}
    unknown = sorted(set(overrides) - valid)
    if unknown:
        raise ValueError(f"unknown {config_cls.__name__} field(s) {', '.join(unknown)}; "
                         f"valid fields: {', '.join(sorted(valid))}")
    config = replace(config_cls(), **overrides)
    return planner_cls(config, gripper if gripper is not None else GripperConfig())
