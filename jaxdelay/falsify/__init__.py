"""Looking for the plants that break a requirement: the falsifier (``shrink``) and its expressions (``predicate``)."""

from jaxdelay.falsify.predicate import OUTCOME_CONSTANTS, Predicate, parse_predicate
from jaxdelay.falsify.shrink import FalsifyResult, falsify, spec_toml

__all__ = ["OUTCOME_CONSTANTS", "FalsifyResult", "Predicate", "falsify", "parse_predicate", "spec_toml"]
