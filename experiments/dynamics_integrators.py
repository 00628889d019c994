"""Integrators for the dynamic simulator: time, evaluations and accuracy, and the cost of the
benchmark regimes.

    python experiments/dynamics_integrators.py                    # methods on a 5 s undamped swing
    python experiments/dynamics_integrators.py --regimes          # also a 49 s swing at 1 kHz and a driven run
    python experiments/dynamics_integrators.py --skip-methods --regimes --swing-rate 100 --compare-pushes
                                                                  # the default swing against SPEC's log
    python experiments/dynamics_integrators.py --skip-methods --checks   # the figures of the physics checks

Part 1: the same undamped +-10 deg two-axis swing (``cablepose.sim.dynamics``) integrated by
scipy's LSODA, DOP853, Radau and BDF at several tolerances; per run the wall time, right-hand-side
evaluations, steps, the largest energy drift relative to the swing's energy (above the
equilibrium) and the largest position difference from a tight reference (DOP853, rtol 1e-11).
Part 2 (``--regimes``): the wall time of ``simulate_regime("swing", 49 s, 1 kHz)`` and of a
driven run, with their motion summary; the swing's statistics are printed beside those of the
prototype's log (SPEC section 10, ``dynamics.SPEC_SWING_LOG``) and, with ``--compare-pushes``,
beside the previous default excitation (instantaneous pushes along the linearized swing modes at
6, 14.5, 23.5 and 31.5 s, no hand). Times are taken on whatever machine runs this (a shared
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


#: The previous default swing (before the pumping hand): blows along the swing modes.
OLD_PUSHES = ((0.0, (3.0, 3.0, 1.0)), (6.0, (25.0, 25.0, 5.0)), (14.5, (18.0, -22.0, 3.0)),
              (23.5, (22.0, 18.0, -4.0)), (31.5, (12.0, -12.0, 2.0)))

ROWS = (("roll amplitude, deg", "roll_amplitude_deg", "roll_amplitude_deg"),
        ("pitch amplitude, deg", "pitch_amplitude_deg", "pitch_amplitude_deg"),
        ("yaw amplitude, deg", "yaw_amplitude_deg", None),
        ("roll frequency, Hz", "roll_frequency_hz", "swing_frequency_hz"),
        ("pitch frequency, Hz", "pitch_frequency_hz", "swing_frequency_hz"),
        ("vertical (bounce) frequency, Hz", "vertical_frequency_hz", "vertical_frequency_hz"),
        ("speed mean, m/s", "speed_mean_mps", "speed_mean_mps"),
        ("speed p95, m/s", "speed_p95_mps", "speed_p95_mps"),
        ("speed peak, m/s", "speed_max_mps", "speed_max_mps"),
        ("angular rate mean, deg/s", "angular_rate_mean_deg_s", "angular_rate_mean_deg_s"),
        ("angular rate peak, deg/s", "angular_rate_max_deg_s", "angular_rate_max_deg_s"),
        ("acceleration p95 / peak, m/s^2", ("acceleration_p95_mps2", "acceleration_max_mps2"), "acceleration_mps2"),
        ("tensions min-max, N", "tension_range_n", "tension_range_n"),
        ("samples with a slack cable", "slack_share", "slack"))


def _cell(ms, key):
    if isinstance(key, tuple):
        return " / ".join(f"{ms[k]:.3g}" for k in key)
    v = ms[key]
    if isinstance(v, list):
        return "-".join(f"{x:.3g}" for x in v)
    return f"{100 * v:.1f}%" if key == "slack_share" else f"{v:.3g}"


def swing_table(columns: dict) -> None:
    """Markdown table: one column per simulated swing (motion summaries), then SPEC's log."""
    names = list(columns)
    print("| statistic | " + " | ".join(names) + " | prototype log (SPEC section 10) |")
    print("|---" * (len(names) + 2) + "|")
    for label, key, spec in ROWS:
        ref = "" if spec is None else D.SPEC_SWING_LOG[spec]
        ref = "-".join(map(str, ref)) if isinstance(ref, list) else str(ref)
        print(f"| {label} | " + " | ".join(_cell(columns[n], key) for n in names) + f" | {ref} |")


def regimes(driven_s: float, swing_rate_hz: float = 1000.0, compare_pushes: bool = False) -> None:
    robot = load_robot()
    w = time.perf_counter()
    sim = D.simulate_regime(robot, "swing", 49.0, swing_rate_hz, progress=True)
    wall = time.perf_counter() - w
    d = sim.metadata["dynamics"]
    print(f"swing 49 s at {swing_rate_hz:g} Hz ({len(sim)} rows): {wall:.1f} s wall, integration "
          f"{d['wall_time_s']:.1f} s, {d['nfev']} evaluations ({d['method']}, rtol {d['rtol']:g})")
    h = d["hand"]
    print(f"  hand: force peak {h['force_max_n']:.2f} N, mean {h['force_mean_n']:.2f} N; work in {h['work_in_j']:.1f} J, "
          f"out {h['work_out_j']:.1f} J")
    columns = {"default swing (pumping hand)": sim.metadata["motion_summary"]}
    if compare_pushes:
        w = time.perf_counter()
        old = D.simulate_swing(robot, 49.0, swing_rate_hz, pushes=OLD_PUSHES, hand=None, progress=True)
        print(f"previous default (blows along the swing modes, no hand): {time.perf_counter() - w:.1f} s wall")
        columns["previous default (blows)"] = old.metadata["motion_summary"]
    swing_table(columns)
    if driven_s <= 0:
        return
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
    p.add_argument("--driven-s", type=float, default=60.0, help="simulated time of the driven run, s (0: none)")
    p.add_argument("--swing-rate", type=float, default=1000.0, help="output rate of the 49 s swing, Hz")
    p.add_argument("--compare-pushes", action="store_true",
                   help="also run the previous default swing (blows, no hand) for the table")
    p.add_argument("--skip-methods", action="store_true", help="skip the method comparison")
    p.add_argument("--checks", action="store_true", help="print the figures of the energy, rest and frequency checks")
    a = p.parse_args()
    if not a.skip_methods:
        methods(a.duration)
    if a.checks:
        checks()
    if a.regimes:
        regimes(a.driven_s, a.swing_rate, a.compare_pushes)


if __name__ == "__main__":
    main()
