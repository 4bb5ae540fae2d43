"""The A* expert: planning, geodesic distance fields, smoothing, resampling and action targets."""

from .geodesic import GeodesicField, geodesic_field
from .plan import ExpertPlan, Unreachable, plan_expert
from .targets import expert_actions, expert_actions_from

__all__ = [
    "ExpertPlan",
    "GeodesicField",
    "Unreachable",
    "expert_actions",
    "expert_actions_from",
    "geodesic_field",
    "plan_expert",
]
