"""Any log shape, every mode: rows out == rows in, and the exit code follows the documented rule
(0 solved rows; 2 bad input, one line; 3 nothing solved; 5 a finding; never 4).

Property-based (hypothesis) over lengths from 1 row, rates 1 Hz - 2 kHz, jittered / repeated /
non-monotonic times, NaN patterns per channel and streams at different rates, through
``cablepose.estimate`` (a :class:`cablepose.io.Log`, no reader checks in the way) and through
the CLI (a CSV log: the reader's checks apply); plus fixed lengths 1, 2, 3, 5, 10, 99, 100,
101, 200 in every mode. Example counts fit the CI budget (the file ran in about 1 min on a loaded
2-core machine).
"""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cablepose.api import estimate
from cablepose.cli import main
from cablepose.io.logs import Log, log_frame, read_table
from cablepose.sim.errors import load_errors, shipped_errors
from cablepose.sim.simulate import simulate
from cablepose.sim.trajectories import paper_trajectory

MODES = ("dk", "batch", "window", "smooth")
LENGTHS = (1, 2, 3, 5, 10, 99, 100, 101, 200)
EXIT_RULE = {0, 2, 3, 5}
SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
                derandomize=True)


@pytest.fixture(scope="module")
def base(robot):
    """Readings of 400 rows of the paper path (realistic errors): slow enough that any rate fits."""
    tr = paper_trajectory(rate_hz=100.0)
    tr = replace(tr, t=tr.t[:400], controlled=tr.controlled[:400])
    sim = simulate(robot, tr, load_errors(robot, shipped_errors("realistic")), seed=11)
    return sim.measurements


@st.composite
def log_shapes(draw, max_rows=250):
    n = draw(st.integers(1, max_rows))
    rate = draw(st.floats(1.0, 2000.0))
    t = np.arange(n) / rate
    timing = draw(st.sampled_from(["uniform", "jitter", "repeat", "backwards"]))
    if timing == "jitter" and n > 1:
        t = t + draw(st.floats(0.0, 0.45)) / rate * np.sin(np.arange(n) * 1.7)
    elif timing == "repeat" and n > 1:
        t[draw(st.integers(1, n - 1))] = t[draw(st.integers(0, n - 2))]
    elif timing == "backwards" and n > 2:
        k = draw(st.integers(1, n - 2))
        t[k], t[k + 1] = t[k + 1], t[k]
    patterns = draw(st.lists(st.sampled_from(["all", "none", "random", "stream", "head"]), min_size=3, max_size=3))
    seed = draw(st.integers(0, 2**16))
    return n, t, timing, patterns, seed


def _readings(base, n, patterns, seed):
    """The first n rows of the base log with a NaN pattern per sensor (lengths, swivels,
    attitude): kept, all missing, random cells, a slower stream (every k-th row) or missing first rows."""
    rng = np.random.default_rng(seed)
    Z = base[np.arange(n) % base.shape[0]].copy()
    for sl, kind in zip((slice(0, 4), slice(4, 8), slice(8, 11)), patterns):
        if kind == "none":
            Z[:, sl] = np.nan
        elif kind == "random":
            Z[:, sl][rng.random((n, sl.stop - sl.start)) < 0.3] = np.nan
        elif kind == "stream":
            k = int(rng.integers(2, 20))
            Z[np.arange(n) % k != 0, sl] = np.nan
        elif kind == "head":
            Z[: int(rng.integers(0, n + 1)), sl] = np.nan
    return Z


def _check_frame(frame, n):
    assert len(frame) == n
    assert {"x", "status", "flags"} <= set(frame.columns)
    X = frame[["x", "y", "z"]].to_numpy(dtype=float)
    assert not np.isinf(X).any()


@pytest.mark.parametrize("mode", MODES)
@settings(max_examples=15, **SETTINGS)
@given(shape=log_shapes())
def test_api_any_shape_rows_out_equal_rows_in(robot, base, mode, shape):
    n, t, timing, patterns, seed = shape
    Z = _readings(base, n, patterns, seed)
    log = Log(t, Z, np.ones(robot.n_channels, dtype=bool), None, None, "<hypothesis>")
    from cablepose.errors import InputError, NothingSolved

    try:
        frame = estimate(log, robot, mode=mode, sensors="sli")
    except (InputError, NothingSolved):
        return  # refused on purpose (e.g. a time that goes back): the documented outcomes
    _check_frame(frame, n)


@pytest.mark.parametrize("mode", MODES)
@settings(max_examples=10, **SETTINGS)
@given(shape=log_shapes(max_rows=150))
def test_cli_any_shape_follows_the_exit_code_rule(robot, base, mode, shape, tmp_path_factory, capsys):
    n, t, timing, patterns, seed = shape
    Z = _readings(base, n, patterns, seed)
    d = tmp_path_factory.mktemp("shape")
    log = d / "log.csv"
    log_frame(robot, t, Z).to_csv(log, index=False)
    out = d / "est.csv"
    rc = main(["estimate", str(log), "--mode", mode, "--units", "time=s", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc in EXIT_RULE, err
    if rc == 2:
        assert len([line for line in err.strip().splitlines() if "error" in line]) == 1
        assert np.any(np.diff(t) <= 0), err  # only the times are bad input here
    else:
        assert np.all(np.diff(t) > 0)
        _check_frame(read_table(out), n)
        if rc == 3:
            assert "no row has a pose" in err  # the documented exit-3 message


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("n", LENGTHS)
def test_fixed_lengths_in_every_mode(robot, base, mode, n, tmp_path):
    log = tmp_path / "log.parquet"
    from cablepose.io.logs import write_log

    write_log(log, log_frame(robot, np.arange(n) / 100.0, base[:n]))
    out = tmp_path / "e.parquet"
    rc = main(["estimate", str(log), "--mode", mode, "--out", str(out), "--quiet", "--units", "time=s"])
    assert rc == 0  # rows solved (3 would be none), no finding (5) on a healthy log
    _check_frame(read_table(out), n)
