"""Estimation: range measurements, the range-only EKF, its initialiser, the tracker and the target
model set the service runs."""

from rangeloc_mav.estimation.estimate import Estimate
from rangeloc_mav.estimation.measurements import RangeMeasurement, Rejection, check_range
from rangeloc_mav.estimation.model_set import TargetModelSet
from rangeloc_mav.estimation.tracker import TargetTracker, TrackerUpdate

__all__ = ["Estimate", "RangeMeasurement", "Rejection", "TargetModelSet", "TargetTracker", "TrackerUpdate",
           "check_range"]
