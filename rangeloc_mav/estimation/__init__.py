"""Estimation: range measurements, the range-only EKF, its initialiser and the tracker."""

from rangeloc_mav.estimation.estimate import Estimate
from rangeloc_mav.estimation.measurements import RangeMeasurement, Rejection, check_range
from rangeloc_mav.estimation.tracker import TargetTracker, TrackerUpdate

__all__ = ["Estimate", "RangeMeasurement", "Rejection", "TargetTracker", "TrackerUpdate", "check_range"]
