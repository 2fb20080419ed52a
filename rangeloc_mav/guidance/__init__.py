"""Guidance: the paper's optimal heading (the law), information metrics, reference solvers."""

from rangeloc_mav.guidance.information import (
    FisherAccumulator,
    PosteriorCRLB,
    one_step_det,
    pcrlb_series,
)
from rangeloc_mav.guidance.law import (
    HeadingDecision,
    decide_heading,
    information_gain,
    optimal_heading,
    wrap_angle,
)
from rangeloc_mav.guidance.reference import brute_force_heading, pso_heading

__all__ = [
    "FisherAccumulator",
    "HeadingDecision",
    "PosteriorCRLB",
    "brute_force_heading",
    "decide_heading",
    "information_gain",
    "one_step_det",
    "optimal_heading",
    "pcrlb_series",
    "pso_heading",
    "wrap_angle",
]
