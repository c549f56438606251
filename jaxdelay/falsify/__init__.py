"""Looking for the plants that break a requirement: the falsifier (``shrink``), its expressions (``predicate``) and
the worst-case search by gradient ascent through the closed loop (``worst``; needs optax, the ``search`` extra)."""

from jaxdelay.falsify.predicate import OUTCOME_CONSTANTS, Predicate, parse_predicate
from jaxdelay.falsify.shrink import FalsifyResult, falsify
from jaxdelay.falsify.worst import OBJECTIVES, WorstCaseResult, WorstPlant, objective_gradient, worst_case

__all__ = [
    "OBJECTIVES",
    "OUTCOME_CONSTANTS",
    "FalsifyResult",
    "Predicate",
    "WorstCaseResult",
    "WorstPlant",
    "falsify",
    "objective_gradient",
    "parse_predicate",
    "worst_case",
]
