"""Guidance: the paper's optimal heading (the law), information metrics, reference solvers."""

from rangeloc_mav.guidance.law import (
    HeadingDecision,
    decide_heading,
    information_gain,
    optimal_heading,
    wrap_angle,
)

__all__ = ["HeadingDecision", "decide_heading", "information_gain", "optimal_heading", "wrap_angle"]
