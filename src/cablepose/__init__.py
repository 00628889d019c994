"""cablepose: pose estimation for underactuated cable-driven parallel robots.

``cablepose.estimate(log, robot=None, mode="dk", **options)`` returns the estimate table the
command line writes; ``cablepose.to_frame(result, robot)`` and ``cablepose.pose_std(result)``
work on the solvers' result objects (see :mod:`cablepose.api`). Importing the package is
cheap: numpy, pandas and gtsam load on first use.
"""

__version__ = "0.1.0"
__all__ = ["__version__", "estimate", "to_frame", "pose_std", "pose_key", "twist_key"]


def __getattr__(name):
    if name in ("estimate", "to_frame", "pose_std", "pose_key", "twist_key"):
        from cablepose import api

        return getattr(api, name)
    raise AttributeError(f"module 'cablepose' has no attribute {name!r}")
