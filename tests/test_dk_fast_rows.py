"""solve_trajectory's compiled per-row path (``dk._CompiledRows``, issue 19's dk speed) gives
exactly what the reference path gives (every row through ``solve_sample``, ``dk.FAST_ROWS =
False``): the same poses, statuses, iterations, costs, covariances, residuals, flags and messages,
with and without statics rows, fault detection and the plausibility check, on rows with gaps,
spikes the gate drops, infinite readings, too few readings and exactly six readings."""

import numpy as np
import pytest

FIELDS = ("xyz_rpy", "iterations", "cost", "grad_norm", "step_norm", "condition", "covariance", "residuals")


def _log(robot, samples=600, seed=5):
    from cablepose.sim.errors import load_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import paper_trajectory

    sim = simulate(robot, paper_trajectory(samples=samples), load_errors(robot, "table3_gaussian"), seed=seed)
    Z = np.array(sim.measurements, dtype=float)
    n = robot.n_cables
    Z[40:55, 1] = np.nan  # a gap
    Z[90, 2] += 0.3  # a length spike the gate drops
    Z[130, n + 1] += 0.5  # a swivel spike
    Z[170, 0] = np.inf  # an infinite reading
    Z[210, :] = np.nan  # nothing
    Z[250, : 2 * n - 1] = np.nan  # too few readings
    Z[290:300, n:2 * n] = np.nan  # exactly six readings (lengths, roll, pitch): the immediate plausibility check
    Z[330:335, 2 * n:] = np.nan  # no attitude
    return sim.t, Z


def _same(a, b):
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert [s.value for s in a.status] == [s.value for s in b.status]
    assert list(a.flags) == list(b.flags)
    assert list(a.message) == list(b.message)


@pytest.mark.parametrize("case", ["statics_motion_faults", "statics_declared", "plain_faults", "plain_no_checks",
                                  "no_covariance_li"])
def test_fast_rows_equal_solve_sample(robot, monkeypatch, case):
    pytest.importorskip("numba")
    from cablepose.solvers import dk
    from cablepose.solvers.faults import FaultSettings
    from cablepose.solvers.plausibility import PlausibilityCheck
    from cablepose.solvers.termination import set_b

    t, Z = _log(robot)
    term = set_b(robot, 3.0)
    kw = {
        "statics_motion_faults": dict(statics=True, statics_motion=True, faults=FaultSettings(),
                                      plausibility=PlausibilityCheck()),
        "statics_declared": dict(statics=True, faults=FaultSettings(), plausibility=PlausibilityCheck()),
        "plain_faults": dict(faults=FaultSettings(), plausibility=PlausibilityCheck()),
        "plain_no_checks": dict(faults=None, plausibility=None),
        "no_covariance_li": dict(sensors="li", covariance=False, faults=None, plausibility=PlausibilityCheck()),
    }[case]
    calls = {"fast": 0, "run": 0}
    orig_solve, orig_run = dk._CompiledRows.solve, dk._CompiledRows.run

    def counted(self, *a):
        calls["fast"] += 1
        return orig_solve(self, *a)

    def counted_run(self, i0, *a):
        j = orig_run(self, i0, *a)
        calls["run"] += j - i0
        return j

    monkeypatch.setattr(dk._CompiledRows, "solve", counted)
    monkeypatch.setattr(dk._CompiledRows, "run", counted_run)
    new = dk.solve_trajectory(robot, Z, term, t=t, **kw)
    assert calls["fast"] + calls["run"] >= len(Z)  # the fast paths gave every row (some more than once)
    assert calls["run"] > len(Z) // 2 and calls["fast"] > 0  # both: the compiled runs and the single rows
    monkeypatch.setattr(dk, "FAST_ROWS", False)
    calls["fast"] = calls["run"] = 0
    ref = dk.solve_trajectory(robot, Z, term, t=t, **kw)
    assert calls["fast"] + calls["run"] == 0
    _same(new, ref)
    statuses = {s.value for s in ref.status}
    assert {"nonfinite_measurement", "too_few_measurements"} <= statuses or case == "no_covariance_li"
    if kw.get("faults") is not None:
        assert any("dropped:" in f for f in ref.flags)  # the gate ran on some rows


def test_fast_rows_diverge_test_can_fail(robot, monkeypatch):
    """The comparison above sees a changed fast path (a perturbed start pose)."""
    pytest.importorskip("numba")
    from cablepose.solvers import dk
    from cablepose.solvers.termination import set_b

    t, Z = _log(robot, samples=400)
    term = set_b(robot, 3.0)
    orig = dk._start_arrays
    monkeypatch.setattr(dk, "_start_arrays", lambda initial: tuple(a + 1e-9 for a in orig(initial)))
    # (the compiled runs and the single rows both take their start from _start_arrays)
    new = dk.solve_trajectory(robot, Z, term, t=t, faults=None)
    monkeypatch.setattr(dk, "FAST_ROWS", False)
    ref = dk.solve_trajectory(robot, Z, term, t=t, faults=None)
    with pytest.raises(AssertionError):
        _same(new, ref)
