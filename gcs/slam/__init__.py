"""EKF visual-inertial odometry (paper §4–§5): state, propagation, features, update, manager."""

from gcs.slam.ekf import Ekf
from gcs.slam.state import Feature, State

__all__ = ["Ekf", "Feature", "State"]
