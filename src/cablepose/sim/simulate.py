"""Simulate what the prototype would log: statics-consistent poses along a commanded path and
sensor readings with configurable errors (SPEC sections 5-7, 9)."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from cablepose import __version__
from cablepose.io.logs import log_frame, write_log
from cablepose.models.measurements import measurable_channels, predict
from cablepose.models.robot import Robot
from cablepose.models.rotations import rotation_from_rpy
from cablepose.sim.errors import ErrorConfig, apply_errors
from cablepose.sim.statics import StaticsResult, settle_slack, solve_statics
from cablepose.sim.streams import STREAMS, StreamConfig, apply_rates, stream_readings
from cablepose.sim.trajectories import Trajectory, robot_controlled
from cablepose.sim.tensions import tension_readings, tension_stream_metadata

__all__ = ["Simulation", "simulate", "simulation_frame", "save_simulation", "measure", "check_simulation_size",
           "simulation_bytes", "available_memory_bytes"]


@dataclass(frozen=True, eq=False)
class Simulation:
    t: np.ndarray  # (N,)
    truth: np.ndarray  # (N, 6) x, y, z, roll, pitch, yaw
    tensions_n: np.ndarray  # (N, n)
    clean: np.ndarray  # (N, m) model values at the truth
    measurements: np.ndarray  # (N, m) readings with errors (NaN = dropout)
    statics: StaticsResult  # dynamic runs: the integrated poses and tensions, converged = valid state
    metadata: dict
    #: true body twist [omega, v] (N, 6) in the platform frame (GTSAM Pose3 tangent order; dynamic runs)
    twist_body: np.ndarray | None = None
    #: (N, n) load-cell readings of the tensions (``cablepose.sim.tensions``; None: the log's
    #: tensions are the true ones)
    measured_tensions_n: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.t.size)


#: Copies of a row's ~2 + 2n + 2m + 12 floats alive at the peak of a simulation (the arrays of
#: a Simulation, the statics or integrator state, the error models' temporaries, the table
#: written): 2.1 kB per row of the 4-cable robot. Measured peak RSS growth per row, 4-cable
#: robot: quasi-static 0.77 kB (20 s -> 200 s at 1 kHz: 201 -> 340 MB), swing 1.8 kB (10 s ->
#: 60 s at 1 kHz: 244 -> 332 MB).
_COPIES = 6


def simulation_bytes(robot: Robot, rows: float) -> float:
    """Peak memory (bytes) a simulation of ``rows`` rows needs, roughly."""
    per_row = 8.0 * (2 + 2 * robot.n_cables + 2 * robot.n_channels + 12) * _COPIES
    return float(rows) * per_row


def available_memory_bytes() -> float | None:
    """MemAvailable of /proc/meminfo (bytes), else the free physical pages; None if unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0
    except OSError:
        pass
    try:
        import os

        return float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def check_simulation_size(robot: Robot, rows: float, what: str, available: float | None = None) -> None:
    """Refuse (:class:`~cablepose.errors.ConfigError`) a simulation of ``rows`` rows that would not
    fit in memory, before anything is allocated. ``what`` names the options that set the size
    (e.g. ``"--rate 1e+09 Hz x --duration 1 s"``); ``available``: bytes (default: the machine's)."""
    from cablepose.errors import ConfigError

    if not np.isfinite(rows) or rows > 2**40:
        raise ConfigError(f"{what}: {rows:.3g} rows is not a simulation size; lower the rate or the duration")
    need = simulation_bytes(robot, rows)
    have = available_memory_bytes() if available is None else float(available)
    if have is not None and need > have:
        raise ConfigError(f"{what}: {rows:.4g} rows would need about {need / 2**30:.3g} GiB of memory, "
                          f"{have / 2**30:.3g} GiB are available; lower the rate or the duration "
                          f"(or simulate in parts)")


def robot_metadata(robot: Robot) -> dict:
    robot_text = Path(robot.source).read_text() if Path(robot.source).exists() else ""
    return {
        "cablepose_version": __version__,
        "robot_file": robot.source,
        "robot_name": robot.name,
        "robot_toml": robot_text,
        "robot_sha256": hashlib.sha256(robot_text.encode()).hexdigest(),
    }


def _rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of a rotation matrix (GTSAM's Rot3.Logmap)."""
    import gtsam

    return np.asarray(gtsam.Rot3.Logmap(gtsam.Rot3(np.asarray(R, dtype=float))), dtype=float)


def measure(robot: Robot, t, truth_xyz_rpy, tensions_n, errors: ErrorConfig | None, seed: int = 0,
            streams: StreamConfig | None = None, pose_fn=None, slack_lengths_m=None,
            slack_lengths_fn=None) -> tuple[np.ndarray, np.ndarray, dict]:
    """The sensor pipeline shared by the quasi-static and the dynamic simulators.

    clean = h(truth) at the row times (eq. 4); the streams' error-free readings (latency,
    AHRS mounting: ``cablepose.sim.streams``; ``pose_fn`` gives the true pose at any time);
    the error models; then each stream's rate (NaN on the rows it does not report).
    ``slack_lengths_m`` (N, n): the paid-out length a length encoder reads where it differs
    from eq. 3 at the pose (a slack cable; NaN elsewhere), in ``clean`` too;
    ``slack_lengths_fn``: the same at any times, for a delayed length stream.
    Returns (clean (N, m), measurements (N, m), metadata): the stream settings and the
    simulated truth of every calibration parameter (offsets, mounting, latencies).
    """
    streams = StreamConfig() if streams is None else streams
    X = np.asarray(truth_xyz_rpy, dtype=float)
    ok = np.isfinite(X).all(axis=1)
    clean = np.full((X.shape[0], robot.n_channels), np.nan)
    if ok.any():
        pred = predict(robot, rotation_from_rpy(X[ok, 3:]), X[ok, :3], jacobians=False)
        clean[ok] = np.where(pred.valid.all(axis=1)[:, None], pred.h, np.nan)
    if slack_lengths_m is not None:
        lsl = robot.channel_slices()["l"]
        paid = np.asarray(slack_lengths_m, dtype=float)
        clean[:, lsl] = np.where(np.isfinite(paid), paid, clean[:, lsl])
    if streams.is_identity:
        readings = clean
    else:
        if pose_fn is None:
            raise ValueError("streams with latency or an AHRS mounting rotation need pose_fn (the pose at any time)")
        readings = stream_readings(robot, t, streams, pose_fn, clean_at_t=clean,
                                   pose_at_t=(rotation_from_rpy(X[:, 3:]), X[:, :3]), lengths_fn=slack_lengths_fn)
    truth: dict = {}
    Z = apply_errors(robot, errors, t, readings, tensions_n, seed, truth=truth)
    Z = apply_rates(robot, t, Z, streams)
    Z[:, ~measurable_channels(robot)] = np.nan  # an anchor cable has no swivel encoder
    sl = robot.channel_slices()
    off, drift = truth["offset"], truth["drift_per_s"]
    lat = {name: streams.stream(name).latency_s for name in STREAMS}
    calib = {
        "length_offsets_m": off[sl["l"]].tolist(),
        "swivel_offsets_rad": off[sl["s"]].tolist(),
        "attitude_offsets_rad": off[sl["i"]].tolist(),
        "attitude_drift_rad_per_s": drift[sl["i"]].tolist(),
        "length_scale_errors": truth["scale"][sl["l"]].tolist(),
        "ahrs_mounting_rpy_rad": list(streams.ahrs_mounting_rpy_rad),
        "ahrs_mounting_rotvec_rad": _rotvec(streams.platform_R_ahrs).tolist(),
        "latency_s": lat,
        "time_offsets_s": {"attitude_minus_lengths": lat["attitude"] - lat["lengths"],
                           "swivels_minus_lengths": lat["swivels"] - lat["lengths"]},
        "convention": "reading = (1 + scale error) model(pose at t - latency, AHRS frame = platform frame @ "
                      "mounting) + offset (+ drift * (t - t0)) + the other error models, in the order of the "
                      "error configuration; mounting rotvec: platform_R_ahrs = Exp(rotvec)",
    }
    return clean, Z, {"streams": streams.metadata(), "calibration_truth": calib}


def _slack_lengths(st: StaticsResult) -> np.ndarray:
    """(N, n) the paid-out length of each slack cable (NaN for a taut one or an unsettled sample)."""
    N, n = st.tensions_n.shape
    if st.slack_cables is None or st.paid_out_m is None:
        return np.full((N, n), np.nan)
    return np.where(st.slack_cables & st.converged[:, None], st.paid_out_m, np.nan)


def simulate(robot: Robot, trajectory: Trajectory, errors: ErrorConfig | None, seed: int = 0,
             path_spacing_m: float = 0.005, streams: StreamConfig | None = None, *, slack: bool = True) -> Simulation:
    """Solve the statics along ``trajectory``, evaluate the models and add the errors.

    Where the commanded pose's equilibrium needs a cable to push, that cable hangs slack
    (:func:`cablepose.sim.statics.settle_slack`): the truth is the pose the taut cables hold at
    the paid-out lengths, the slack cable's tension is 0, its length reading is its paid-out
    length (longer than its straight line at the pose) and its swivel follows the straight line.
    ``slack=False``: the commanded equilibrium instead, pushing cable and all (the simulator
    before; a truth the estimators' statics cannot balance with tensions >= 0, i.e. a force their
    model lacks, for tests of that model error).

    Samples whose statics did not converge (or whose geometry is invalid) carry NaN readings
    and are counted in the metadata; the run goes on. ``streams``: per-stream rates,
    latencies and the AHRS mounting (a stream with latency d reads the statics pose at the
    controlled coordinates interpolated at t - d).
    """
    C_robot = robot_controlled(robot, trajectory.controlled)
    settle = settle_slack if slack else (lambda _robot, result: result)
    st = settle(robot, solve_statics(robot, C_robot, path_spacing_m=path_spacing_m))
    X = st.xyz_rpy
    Xv = np.where(st.converged[:, None], X, np.nan)
    t_path = np.asarray(trajectory.t, dtype=float)
    solved: dict = {}

    def statics_at(times):
        """(inside mask, settled statics at the controlled coordinates interpolated at ``times``)."""
        times = np.asarray(times, dtype=float)
        key = times.tobytes()
        if key not in solved:
            inside = (times >= t_path[0]) & (times <= t_path[-1])
            s2 = None
            if inside.any():
                C = np.stack([np.interp(times[inside], t_path, C_robot[:, k])
                              for k in range(C_robot.shape[1])], axis=1)
                s2 = settle(robot, solve_statics(robot, C, path_spacing_m=path_spacing_m))
            solved.clear()  # one time grid per stream latency: keep the last only
            solved[key] = (inside, s2)
        return solved[key]

    def pose_fn(times):
        inside, s2 = statics_at(times)
        out = np.full((inside.size, 6), np.nan)
        if s2 is not None:
            out[inside] = np.where(s2.converged[:, None], s2.xyz_rpy, np.nan)
        return rotation_from_rpy(out[:, 3:]), out[:, :3]

    def lengths_fn(times):
        inside, s2 = statics_at(times)
        out = np.full((inside.size, robot.n_cables), np.nan)
        if s2 is not None:
            out[inside] = _slack_lengths(s2)
        return out

    clean, Z, smeta = measure(robot, t_path, Xv, st.tensions_n, errors, seed, streams, pose_fn,
                              slack_lengths_m=_slack_lengths(st), slack_lengths_fn=lengths_fn)
    in_bounds = ((st.tensions_n >= robot.tension_min_n) & (st.tensions_n <= robot.tension_max_n)).all(axis=1)
    meta = {
        **robot_metadata(robot),
        "seed": int(seed),
        "errors_file": None if errors is None else errors.source,
        "errors": None if errors is None else errors.document,
        "trajectory": trajectory.description,
        "samples": int(trajectory.t.size),
        "statics_not_converged": int((~st.converged).sum()),
        "slack_samples": int(st.slack.sum()),
        "outside_tension_bounds": int((~in_bounds).sum()),
        "tension_bounds_n": [robot.tension_min_n, robot.tension_max_n],
        "simulator": "quasi_static",
        **smeta,
    }
    tau_meas = tension_readings(robot, t_path, st.tensions_n, errors, seed)
    if tau_meas is not None:
        meta["tension_stream"] = tension_stream_metadata(robot)
    return Simulation(t_path, X, st.tensions_n, clean, Z, st, meta, measured_tensions_n=tau_meas)


def simulation_frame(robot: Robot, sim: Simulation) -> pd.DataFrame:
    """The log table of SPEC section 9, plus ``statics_converged`` (1/0)."""
    measured = sim.measured_tensions_n is not None
    frame = log_frame(robot, sim.t, sim.measurements, sim.measured_tensions_n if measured else sim.tensions_n,
                      sim.truth)
    if measured:  # the readings in tau1..n, the true tensions beside them
        for i in range(robot.n_cables):
            frame[f"gt_tau{i + 1}"] = sim.tensions_n[:, i]
    frame["statics_converged"] = sim.statics.converged.astype(float)
    return frame


def save_simulation(robot: Robot, sim: Simulation, path) -> Path:
    """Write the log (CSV or Parquet) with the robot file, seed and error models recorded."""
    return write_log(path, simulation_frame(robot, sim), sim.metadata)
