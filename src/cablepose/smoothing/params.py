"""Parameter objects of the smoothers (GTSAM's params-object style; see
:mod:`cablepose.solvers.params` for the rules): :class:`SmootherParams` for
:func:`cablepose.smoothing.smoother.smooth_trajectory` and :class:`WindowParams` for
:func:`cablepose.smoothing.window.run_window`. The defaults live here only;
:mod:`cablepose.pipeline` builds both from :class:`cablepose.config.Config`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from cablepose.smoothing.motion import MotionPrior
from cablepose.smoothing.statuses import DEFAULT_MAX_STD
from cablepose.solvers.params import Params
from cablepose.solvers.termination import Termination

__all__ = ["SmootherParams", "WindowParams", "DEFAULT_GATE_PROBABILITY", "DEFAULT_MOTION_DOF", "WINDOW_OPTIONS"]

#: A channel whose whitened residual squared exceeds the chi-square(1) quantile at 1 - this
#: probability is dropped (|u| > 4.89): about one false rejection per million channel readings.
DEFAULT_GATE_PROBABILITY = 1e-6
#: The Student-t degrees of freedom of ``motion_loss="student"``.
DEFAULT_MOTION_DOF = 4.0


@dataclass(frozen=True)
class SmootherParams(Params):
    """Whole-trajectory smoother (:func:`~cablepose.smoothing.smoother.smooth_trajectory`,
    whose docstring says what each does): ``prior`` (the motion prior), ``sensors``,
    ``init_termination`` (the starting batch DK's ITCs; None: Algorithm 2, 3 sigma), ``loss``
    (``none``, ``huber``, ``cauchy`` or a ``RobustLoss``), the channel gate
    (``gate_probability``, None: off; ``max_gate_rounds``, ``max_gate_fraction``), Gauss-Newton
    (``max_iterations``, ``rel_tol``, ``step_tol``), ``marginals`` / ``marginals_relinearize``,
    ``implementation`` (``vectorized``, ``gtsam``, ``reference``), ``max_std`` (m, rad: the std
    limits of a ``smoothed`` row), ``motion_loss`` (``none``, ``student``) and ``motion_dof``,
    ``systematic`` (the errors that do not average out in the std), ``motion_gate``, and the
    physics factors ``dynamics`` (Newton-Euler between consecutive states; ``dynamics_com``: its
    centre-of-mass offset one estimated variable for the whole log; ``dynamics_com_axes``: its platform-frame components estimated, e.g. ``"xy"``, the
    others at the file's value with their std in the rows' noise) and ``statics`` (with
    ``statics_motion``: each pose's statics noise counts the inertial wrench of the motion its
    neighbours' readings show, :func:`cablepose.models.statics.statics_motion_sigmas`; ``statics_com``:
    without ``dynamics``, the statics rows share one estimated centre-of-mass offset of the whole
    log, its components ``dynamics_com_axes``, prior N(0, the file's ``center_of_mass_std_m``))."""

    prior: MotionPrior = field(default_factory=MotionPrior)
    sensors: str | None = None
    init_termination: Termination | None = None
    loss: Any = "none"
    gate_probability: float | None = DEFAULT_GATE_PROBABILITY
    max_gate_rounds: int = 3
    max_gate_fraction: float = 0.05
    max_iterations: int = 20
    rel_tol: float = 1e-6
    step_tol: float = 1e-8
    marginals: bool = False
    marginals_relinearize: bool = False
    implementation: str = "vectorized"
    max_std: tuple[float, float] = DEFAULT_MAX_STD
    motion_loss: str = "none"
    motion_dof: float = DEFAULT_MOTION_DOF
    systematic: bool = True
    motion_gate: bool = True
    dynamics: bool = False
    dynamics_com: bool = True
    dynamics_com_axes: str = "xy"
    statics: bool = False
    statics_motion: bool = False
    statics_com: bool = True
    tensions: bool = False


#: the fields of :class:`WindowParams` that configure the :class:`~cablepose.smoothing.window.SlidingWindow`
#: itself (its keyword arguments of the same names; ``tests/test_window.py`` holds the defaults equal)
WINDOW_OPTIONS = ("init_termination", "loss", "relinearize_threshold", "relinearize_skip", "relinearize_tol",
                  "anchor_sigma", "twist_sigma", "psd_update_s", "psd_history_s", "alarm_chi2", "alarm_samples",
                  "max_condition", "min_psd", "refresh_every", "damping_sigma", "engine", "max_iterations",
                  "motion_gate")


@dataclass(frozen=True)
class WindowParams(Params):
    """Offline sliding window (:func:`~cablepose.smoothing.window.run_window`): ``lag_s``,
    ``prior``, ``sensors``, ``covariance`` (marginal std of each row as it leaves, at most
    ``marginal_every`` samples before), ``block`` (samples per update), ``max_std``, ``screen``
    (faulty channels rejected first), ``systematic``; and the
    :class:`~cablepose.smoothing.window.SlidingWindow`'s own settings (:data:`WINDOW_OPTIONS`:
    ``loss``, ``init_termination``, iSAM2 relinearization, priors' sigmas, the WNOA q update,
    the alarm, ``max_condition``, ``engine`` (``chain``, ``gtsam``, ``isam2``; None: chain when numba is
    importable), ``max_iterations``, ``motion_gate``)."""

    lag_s: float = 1.0
    prior: MotionPrior = field(default_factory=MotionPrior)
    sensors: str | None = None
    covariance: bool = True
    marginal_every: int = 50
    block: int = 10
    max_std: tuple[float, float] = DEFAULT_MAX_STD
    screen: bool = True
    systematic: bool = True
    init_termination: Termination | None = None
    loss: Any = "none"
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 10
    relinearize_tol: float = 1e-3
    anchor_sigma: float = 1.0
    twist_sigma: float = 10.0
    psd_update_s: float = 5.0
    psd_history_s: float = 10.0
    alarm_chi2: float = 4.0
    alarm_samples: int = 10
    max_condition: float | None = None
    min_psd: float = 1e-10
    refresh_every: int = 50
    damping_sigma: float | None = 0.1
    engine: str | None = None
    max_iterations: int = 2
    motion_gate: bool = True

    def window_options(self) -> dict[str, Any]:
        """The :class:`~cablepose.smoothing.window.SlidingWindow` keyword arguments of these parameters."""
        return {name: getattr(self, name) for name in WINDOW_OPTIONS}
