"""cablepose.parallel.map_jobs: ordered results equal to jobs=1, per-item errors, dead workers."""

import os

import numpy as np
import pytest

from cablepose.parallel import JobsFailed, default_chunksize, map_jobs, unwrap


def _draw(item):
    """A seeded Monte Carlo item; item 3 fails."""
    seed, n = item
    if seed == 3:
        raise ValueError(f"seed {seed} is bad")
    rng = np.random.default_rng(seed)
    return float(rng.normal(size=n).sum()), os.getpid()


def _die(item):
    if item == 2:
        os._exit(7)  # a worker killed mid-item (as a segfault would)
    return item * item


@pytest.mark.parametrize("chunksize", [1, 3])
def test_jobs2_equals_jobs1_in_order_and_reports_a_failing_item(chunksize):
    items = [(s, 1000 + 10 * s) for s in range(8)]
    seen = []
    one = map_jobs(_draw, items, jobs=1)
    two = map_jobs(_draw, items, jobs=2, chunksize=chunksize, on_result=seen.append,
                   cost=lambda it: -it[0])  # reversed submission order: results still in item order
    assert [o.index for o in two] == list(range(8))
    assert sorted(o.index for o in seen) == list(range(8))
    for a, b in zip(one, two):
        assert a.ok == b.ok
        if a.ok:
            assert a.value[0] == b.value[0]  # same seed, same number, bit for bit
    bad = two[3]
    assert not bad.ok and bad.error == "seed 3 is bad" and bad.error_type == "ValueError"
    assert isinstance(bad.exception, ValueError) and "_draw" in bad.traceback
    assert all(o.ok for k, o in enumerate(two) if k != 3)  # one bad item never stops the others
    assert {o.value[1] for o in two if o.ok} - {os.getpid()}  # really ran in other processes
    with pytest.raises(JobsFailed, match=r"1 of 8 items failed: seed3: seed 3 is bad"):
        unwrap(two, labels=[f"seed{s}" for s, _ in items])


def test_unwrap_values_equal_between_jobs():
    items = [(s, 500) for s in (0, 1, 2, 4, 5)]
    a = [v for v, _ in unwrap(map_jobs(_draw, items, jobs=1))]
    b = [v for v, _ in unwrap(map_jobs(_draw, items, jobs=2))]
    assert a == b


def test_a_dead_worker_fails_only_its_item():
    out = map_jobs(_die, range(6), jobs=2)
    assert [o.ok for o in out] == [True, True, False, True, True, True]
    assert [o.value for o in out if o.ok] == [0, 1, 9, 16, 25]
    assert "worker process died" in out[2].error and "7" in out[2].error


def test_default_chunksize():
    assert default_chunksize(8, 2) == 1
    assert default_chunksize(1000, 2) == 125
    assert default_chunksize(0, 2) == 1


def _same(a, b):
    """Equal, NaN equal to NaN, through dicts and lists."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b):
        return True
    return a == b


def test_consistency_study_gives_the_same_numbers_on_the_pool():
    """experiments/consistency.py: its Monte Carlo loops on 2 processes give the sequential rows."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import consistency
    from study_common import static_workspace

    from cablepose.models.robot import load_robot

    robot = load_robot()
    _, X, inside = static_workspace(robot, 0.5, z_m=[0.4], yaw_deg=[0.0])
    poses = X[inside][:3]
    args = (robot, poses, 6, ("realistic", "table3_gaussian"), 0, False, ("sli", "sl"))
    one = consistency.dk_studies(*args, jobs=1)
    two = consistency.dk_studies(*args, jobs=2)
    assert [(r["errors"], r["set"], r["mode"]) for r in two] == [
        (e, s, m) for e in ("realistic", "table3_gaussian") for s in ("sli", "sl") for m in ("dk-A", "dk-B3")]
    assert _same(one, two)
    assert _same(consistency.dk_study(robot, poses, 6, "table3_gaussian", 0, False, ("sl",)), two[6:])
    s1 = consistency.smooth_study(robot, 40, 2, "table3_gaussian", False, ("sli",), jobs=1)
    s2 = consistency.smooth_study(robot, 40, 2, "table3_gaussian", False, ("sli",), jobs=2)
    assert _same(s1, s2) and np.isfinite(s1[0]["rms_pos_mm"])


SLEEPY = '''
import os, sys, time
from pathlib import Path
from cablepose.parallel import map_jobs

def sleepy(i):
    Path(sys.argv[1], f"{os.getpid()}.started").write_text(str(i))
    time.sleep(120)

if __name__ == "__main__":
    try:
        map_jobs(sleepy, range(5), jobs=2)
    except KeyboardInterrupt:
        print("interrupted", flush=True)
        sys.exit(130)
'''


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as fh:
            return any(line.startswith("State:") and "Z" in line for line in fh)
    except FileNotFoundError:
        return True


def test_ctrl_c_stops_the_workers(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    script = tmp_path / "sleepy.py"
    script.write_text(SLEEPY)
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.monotonic() + 120  # not a timing assert: only a bound on a hang
    while len(list(tmp_path.glob("*.started"))) < 2 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.1)
    pids = [int(p.name.split(".")[0]) for p in tmp_path.glob("*.started")]
    assert len(pids) == 2, proc.communicate(timeout=5)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "interrupted" in out, err
    for _ in range(100):
        if all(_gone(p) for p in pids):
            break
        time.sleep(0.1)
    assert all(_gone(p) for p in pids)
    assert len(list(tmp_path.glob("*.started"))) == 2  # the queued items never started


def _lambda_value(item):
    return (lambda: item) if item == 1 else item  # item 1's value cannot be pickled back


def test_a_value_that_does_not_pickle_fails_only_its_item():
    out = map_jobs(_lambda_value, range(4), jobs=2, chunksize=1)
    assert [o.ok for o in out] == [True, False, True, True]
    assert [o.value for o in out if o.ok] == [0, 2, 3]
    assert "pickle" in out[1].error.lower()
