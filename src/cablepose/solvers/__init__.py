"""Per-sample direct kinematics: GTSAM Gauss-Newton (dk), vectorized batch DK, termination rules (ITCs), uncertainty."""
