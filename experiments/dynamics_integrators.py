"""Integrators for the dynamic simulator: time, evaluations and accuracy, and the cost of the
benchmark regimes.

    python experiments/dynamics_integrators.py                    # methods on a 5 s undamped swing
    python experiments/dynamics_integrators.py --regimes          # also a 49 s swing at 1 kHz and a driven run
    python experiments/dynamics_integrators.py --skip-methods --checks   # the figures of the physics checks

Part 1: the same undamped +-10 deg two-axis swing (``cablepose.sim.dynamics``) integrated by
scipy's LSODA, DOP853, Radau and BDF at several tolerances; per run the wall time, right-hand-side
evaluations, steps, the largest energy drift relative to the swing's energy (above the
equilibrium) and the largest position difference from a tight reference (DOP853, rtol 1e-11).
Part 2 (``--regimes``): the wall time of ``simulate_regime("swing", 49 s, 1 kHz)`` and of a
driven run, with their motion summary. Times are taken on whatever machine runs this (a shared
2-core machine here): read ratios, not absolute figures.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from cablepose.models.robot import load_robot
from cablepose.sim import dynamics as D


def _swing_start(robot, params, amplitudes_deg=(10.0, 10.0, 3.0)):
    X_eq, rest, _ = D._locked_at(robot, (0.0, 0.0, 0.5, 0.0), params)
    freqs, shapes = D.swing_modes(robot, X_eq, rest, params)
    y0 = D.initial_state(robot, X_eq)
    y0[7:13] += D._modal_velocity(freqs, shapes, np.deg2rad(amplitudes_deg))
    return y0, rest, X_eq


def methods(duration_s: float) -> list[dict]:
    robot = load_robot()
    params = D.cable_parameters(robot, damping=False)
    y0, rest, X_eq = _swing_start(robot, params)
    t = np.arange(0.0, duration_s + 1e-9, 0.01)
    model = D._Model(robot, params, rest)
    E_eq = D.energy(model, [0.0], D.initial_state(robot, X_eq)[None])[0]
    ref = D.integrate(robot, y0, t, rest, params, method="DOP853", rtol=1e-11, atol=1e-13)
    rows = []
    for method, rtols in (("LSODA", (1e-7, 1e-8, 1e-9)), ("DOP853", (1e-7, 1e-8, 1e-9)), ("Radau", (1e-7, 1e-8)),
                          ("BDF", (1e-7,))):
        for rtol in rtols:
            w = time.perf_counter()
            res = D.integrate(robot, y0, t, rest, params, method=method, rtol=rtol)
            wall = time.perf_counter() - w
            E = D.energy(model, t, res.states)
            rows.append({"method": method, "rtol": rtol, "wall_s": wall, "nfev": res.settings["nfev"],
                         "njev": res.settings["njev"], "steps": res.settings["steps"],
                         "energy_drift_rel": float(np.abs(E - E[0]).max() / (E[0] - E_eq)),
                         "position_error_m": float(np.abs(res.xyz_rpy[:, :3] - ref.xyz_rpy[:, :3]).max())})
            r = rows[-1]
            print(f"{method:7s} rtol {rtol:.0e}: {wall:6.2f} s, {r['nfev']:6d} evaluations ({r['njev']} Jacobians), "
                  f"{r['steps']:6d} steps, energy drift {r['energy_drift_rel']:.1e} of the swing energy, "
                  f"position error {r['position_error_m']:.1e} m", flush=True)
    return rows


def checks() -> None:
    """The figures of the issue's checks (the tests assert the limits): energy drift over 20 s,
    rest at the statics equilibrium, swing frequencies against the linearized model."""
    from cablepose.models.rotations import rotation_angle_between, rotation_from_rpy

    robot = load_robot()
    params = D.cable_parameters(robot, damping=False)
    y0, rest, X_eq = _swing_start(robot, params, (7.0, 7.0, 3.0))
    t = np.arange(0.0, 20.0 + 1e-9, 0.01)
    res = D.integrate(robot, y0, t, rest, params, rtol=1e-9, atol=1e-10)
    model = res._model
    E = D.energy(model, t, res.states)
    E_eq = D.energy(model, [0.0], D.initial_state(robot, X_eq)[None])[0]
    print(f"energy, 20 s undamped +-7 deg swing (LSODA rtol 1e-9): drift {np.abs(E - E[0]).max() / abs(E[0]):.1e} "
          f"of the total, {np.abs(E - E[0]).max() / (E[0] - E_eq):.1e} of the swing energy ({E[0] - E_eq:.2f} J)")
    damped = D.cable_parameters(robot, axial_damping_n_s=400.0, linear_damping_n_s_per_m=40.0,
                                angular_damping_n_m_s=0.8)
    X, rest_d, _ = D._locked_at(robot, (0.3, 0.1, 0.5, 0.0), damped)
    freqs, shapes = D.swing_modes(robot, X, rest_d, damped)
    y = D.initial_state(robot, X)
    y[7:13] += D._modal_velocity(freqs, shapes, np.deg2rad((8.0, 8.0, 3.0)))
    y[0:3] += [0.01, -0.01, 0.005]
    r = D.integrate(robot, y, np.linspace(0.0, 6.0, 601), rest_d, damped)
    f = r.xyz_rpy[-1]
    ang = rotation_angle_between(rotation_from_rpy(f[3:])[None], rotation_from_rpy(X[3:])[None])[0]
    print(f"damped run at (0.3, 0.1, 0.5) after 6 s: {np.linalg.norm(f[:3] - X[:3]) * 1e3:.2e} mm, "
          f"{np.rad2deg(ang):.2e} deg from the statics pose")
    freqs, shapes = D.swing_modes(robot, X_eq, rest, params)
    for k, amplitude, periods in ((0, np.deg2rad(0.2), 3), (1, np.deg2rad(0.2), 3), (2, np.deg2rad(0.2), 3),
                                  (3, 1e-5, 6)):
        y = D.initial_state(robot, X_eq)
        y[7:13] += amplitude * 2 * np.pi * freqs[k] * shapes[k][:6]
        j = int(np.argmax(np.abs(shapes[k][:6])))
        tt = np.linspace(0.0, periods / freqs[k], periods * 400 + 1)
        sig = D.integrate(robot, y, tt, rest, params, rtol=1e-9).states[:, 7 + j]
        s = np.sign(sig)
        idx = np.flatnonzero(s[:-1] * s[1:] < 0)
        tc = tt[idx] - sig[idx] * (tt[idx + 1] - tt[idx]) / (sig[idx + 1] - sig[idx])
        measured = (tc.size - 1) / (2 * (tc[-1] - tc[0]))
        print(f"mode {k}: linearized {freqs[k]:.4f} Hz, simulated {measured:.4f} Hz "
              f"({100 * (measured / freqs[k] - 1):+.3f}%)")


def regimes(driven_s: float) -> None:
    robot = load_robot()
    w = time.perf_counter()
    sim = D.simulate_regime(robot, "swing", 49.0, 1000.0, progress=True)
    wall = time.perf_counter() - w
    d = sim.metadata["dynamics"]
    print(f"swing 49 s at 1 kHz ({len(sim)} rows): {wall:.1f} s wall, integration {d['wall_time_s']:.1f} s, "
          f"{d['nfev']} evaluations ({d['method']}, rtol {d['rtol']:g})")
    print("  motion:", {k: (np.round(v, 3).tolist() if isinstance(v, list) else round(v, 3))
                        for k, v in sim.metadata["motion_summary"].items()})
    w = time.perf_counter()
    sim = D.simulate_regime(robot, "driven", driven_s, 100.0, progress=True)
    wall = time.perf_counter() - w
    d = sim.metadata["dynamics"]
    print(f"driven eq. 18 path, first {driven_s:g} s at 100 Hz ({len(sim)} rows): {wall:.1f} s wall, integration "
          f"{d['wall_time_s']:.1f} s, {d['nfev']} evaluations")
    print("  motion:", {k: (np.round(v, 3).tolist() if isinstance(v, list) else round(v, 3))
                        for k, v in sim.metadata["motion_summary"].items()})


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=5.0, help="simulated time of the method comparison, s")
    p.add_argument("--regimes", action="store_true", help="also time the 49 s swing at 1 kHz and a driven run")
    p.add_argument("--driven-s", type=float, default=60.0, help="simulated time of the driven run, s")
    p.add_argument("--skip-methods", action="store_true", help="skip the method comparison")
    p.add_argument("--checks", action="store_true", help="print the figures of the energy, rest and frequency checks")
    a = p.parse_args()
    if not a.skip_methods:
        methods(a.duration)
    if a.checks:
        checks()
    if a.regimes:
        regimes(a.driven_s)


if __name__ == "__main__":
    main()
