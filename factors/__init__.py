"""GTSAM factors and measurement models used by fgo_nav (graph and EKF share them)."""
