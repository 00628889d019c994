"""Speed and memory of every estimation mode, each beside a same-run baseline.

    python experiments/bench_all.py --out bench.md                       # 73,891 and 365,000 samples, 5 repeats
    python experiments/bench_all.py --quick --out bench.md               # 4,000 and 20,000 samples, 3 repeats
    python experiments/bench_all.py --baseline-rev affbdeb --repeats 3 --out bench.md

The simulated eq. 18 log (Table 3 Gaussian errors, seed 1, sensors ``--sensors``) of each size is
written once (cached in ``/tmp/cablepose_bench_logs``). Every measurement runs in a fresh child
process that reads the log, builds the options exactly as ``cablepose estimate LOG --mode M`` does
(defaults only: the smoothers compute marginals) and times ``run_estimate``; the child's peak
resident memory comes from ``os.wait4`` (``getrusage(RUSAGE_CHILDREN)`` of that child). Each
figure is the median of ``--repeats`` runs (``--repeats-large`` for the largest size).

Baselines, measured in the same run:
- the same mode on the package as committed at ``--baseline-rev`` (default: the first commit of
  the day's main, ``affbdeb``), i.e. "today's" implementation, its runs interleaved with the
  working tree's (now first in even pairs, the baseline first in odd ones); besides the ratio of
  the medians, the table gives each pair's speed-up (baseline / now) as a median and range, on
  the wall seconds and on the child's CPU seconds of the timed call (on a loaded machine the CPU
  seconds vary much less: a run waiting for a core does not count);
- the vectorized model evaluation of every sample with Jacobians (``models.measurements.predict``),
  a floor that also shows how loaded the machine was.
Also: DK's per-sample time distribution (mean, p99; by timing each ``solve_sample`` call),
``cablepose --help`` start-up, and ``estimate LOG1..LOG8 --jobs 2`` against the
eight runs one after the other when the CLI has ``--jobs``. The machine has 2 cores shared with
other jobs: timings are taken under load and are rough.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import is_ok, markdown_table, package_description, revision_env, run_child  # noqa: E402

MODES = ("dk", "batch", "window", "smooth")
#: The module of each mode's solver, imported before a run is timed.
SOLVER_MODULES = {"dk": "cablepose.solvers.dk", "batch": "cablepose.solvers.batch",
                  "window": "cablepose.smoothing.window", "smooth": "cablepose.smoothing.smoother"}
LOG_DIR = Path("/tmp/cablepose_bench_logs")
DEFAULT_BASELINE = "affbdeb"
#: ``cablepose ARGS`` as the console script runs it, with this interpreter (and PYTHONPATH for a baseline).
CLI = [sys.executable, "-c", "import sys; from cablepose.cli import main; sys.exit(main(sys.argv[1:]))"]


# ----------------------------------------------------------------------------- child
def child(mode: str, log_path: str, sensors: str, out_json: str) -> None:
    import resource

    from cablepose.cli import build_parser
    from cablepose.io.logs import read_log
    from cablepose.models.robot import load_robot

    robot = load_robot()
    log = read_log(log_path, robot)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    result = {"rss_before_mb": rss0}
    if mode == "model":
        from cablepose.models.measurements import predict
        from cablepose.models.rotations import rotation_from_rpy

        X = log.ground_truth
        t0, c0 = time.perf_counter(), time.process_time()
        predict(robot, rotation_from_rpy(X[:, 3:]), X[:, :3], jacobians=True)
        result["seconds"] = time.perf_counter() - t0
        result["cpu_seconds"] = time.process_time() - c0
    else:
        import importlib

        from cablepose.cli.estimate import run_estimate

        # the mode's modules are imported before the clock, as the command line does before its
        # solve (cli.common.load_solvers), so an import moved into the pipeline is not timed as
        # estimation (the pipeline's own import was 0.6 s here against 0.1 s at the baseline)
        for name in ("cablepose.pipeline", SOLVER_MODULES.get(mode, "")):
            try:
                importlib.import_module(name)
            except ImportError:  # a revision without it
                pass
        out_path = str(Path(tempfile.gettempdir()) / f"bench_all_{os.getpid()}.parquet")
        args = build_parser().parse_args(["estimate", log_path, "--mode", mode, "--sensors", sensors,
                                          "--out", out_path, "--quiet"])
        per = []
        if mode == "dk":
            import cablepose.solvers.dk as dkmod

            inner = dkmod.solve_sample

            def timed(*a, **k):
                t = time.perf_counter()
                r = inner(*a, **k)
                per.append(time.perf_counter() - t)
                return r

            dkmod.solve_sample = timed
        t0, c0 = time.perf_counter(), time.process_time()
        out = run_estimate(robot, log, args, mode)
        result["seconds"] = time.perf_counter() - t0
        result["cpu_seconds"] = time.process_time() - c0
        frame = out[0]
        result["ok"] = int(sum(is_ok(s) for s in frame["status"].astype(str)))
        if per:
            a = np.array(per)
            result.update(per_sample_mean_ms=1e3 * a.mean(), per_sample_p99_ms=1e3 * np.percentile(a, 99),
                          per_sample_calls=int(a.size))
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    Path(out_json).write_text(json.dumps(result))


# ----------------------------------------------------------------------------- parent
def make_log(samples: int, sensors_errors: str, seed: int) -> Path:
    LOG_DIR.mkdir(parents=True, exist_ok=True)
    path = LOG_DIR / f"paper_{samples}_{sensors_errors}_{seed}.parquet"
    if path.exists():
        return path
    from cablepose.models.robot import load_robot
    from cablepose.sim.errors import load_errors
    from cablepose.sim.simulate import save_simulation, simulate
    from cablepose.sim.trajectories import paper_trajectory

    robot = load_robot()
    t0 = time.perf_counter()
    sim = simulate(robot, paper_trajectory(samples=samples), load_errors(robot, sensors_errors), seed=seed)
    tmp = path.with_suffix(f".{os.getpid()}.parquet")
    save_simulation(robot, sim, tmp)
    tmp.rename(path)
    print(f"simulated {samples} samples in {time.perf_counter() - t0:.1f} s -> {path}", flush=True)
    return path


def prefix_log(log: Path, rows: int) -> Path:
    """The first ``rows`` rows of a cached log, cached beside it."""
    out = log.with_name(f"{log.stem}_first{rows}.parquet")
    if not out.exists():
        import pandas as pd
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.Table.from_pandas(pd.read_parquet(log).iloc[:rows], preserve_index=False)
        table = table.replace_schema_metadata(pq.read_schema(log).metadata)
        tmp = out.with_suffix(f".{os.getpid()}.parquet")
        pq.write_table(table, tmp)
        tmp.rename(out)
    return out


def measure_once(mode, log, sensors, env, timeout):
    """One child run: its JSON figures and peak RSS, or ``{"failed": why}``."""
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as fh:
        jpath = fh.name
    cmd = [sys.executable, __file__, "--child", mode, str(log), "--sensors", sensors, "--json", jpath]
    rc, _, err, wall, rss = run_child(cmd, env=env, timeout=timeout)
    if rc != 0:
        Path(jpath).unlink(missing_ok=True)
        last = err.strip().splitlines()[-1][:120] if err.strip() else ""
        return {"failed": f"rc {rc}" + (" (SIGSEGV)" if rc == -11 else "") + (f": {last}" if last else "")}
    r = json.loads(Path(jpath).read_text())
    Path(jpath).unlink()
    r["child_peak_mb"] = rss
    return r


def summarize(runs):
    """Medians of the runs' figures, their count and the spread of their seconds."""
    failed = [r for r in runs if "failed" in r]
    if failed:
        return failed[0]
    out = {k: float(np.median([r[k] for r in runs])) for k in runs[0] if isinstance(runs[0][k], (int, float))}
    out["n"] = len(runs)
    out["spread"] = (min(r["seconds"] for r in runs), max(r["seconds"] for r in runs))
    return out


def measure(mode, log, sensors, env, repeats, timeout):
    runs = []
    for _ in range(repeats):
        runs.append(measure_once(mode, log, sensors, env, timeout))
        if "failed" in runs[-1]:
            break
    return summarize(runs)


def measure_paired(mode, log, sensors, env, base_env, repeats, timeout):
    """(now, baseline, per-pair speed-ups) with the runs interleaved (now first in even pairs, the
    baseline first in odd ones), so that a change of machine load hits both. The speed-ups are
    baseline / now of each pair, on the wall seconds (``seconds``) and on the child's CPU seconds
    (``cpu_seconds``: under load they vary much less)."""
    cur, base = [], []
    for i in range(repeats):
        for which in ((cur, env), (base, base_env)) if i % 2 == 0 else ((base, base_env), (cur, env)):
            which[0].append(measure_once(mode, log, sensors, which[1], timeout))
        if any("failed" in r for r in cur + base):
            break
    pairs = {}
    if not any("failed" in r for r in cur + base):
        for key in ("seconds", "cpu_seconds"):
            if all(key in r for r in cur + base):
                pairs[key] = [b[key] / a[key] for a, b in zip(cur, base)]
    return summarize(cur), summarize(base), pairs


def help_time(env, repeats):
    ts = []
    for _ in range(repeats):
        rc, _, _, wall, _ = run_child(CLI + ["--help"], env=env)
        ts.append(wall if rc == 0 else np.nan)
    return float(np.median(ts))


def has_jobs(env) -> bool:
    rc, out, _, _, _ = run_child(CLI + ["estimate", "--help"], env=env)
    return rc == 0 and "--jobs" in out


def jobs_bench(log, sensors, env, n_logs=8, mode="dk"):
    with tempfile.TemporaryDirectory() as tmp:
        logs = []
        for i in range(n_logs):
            p = Path(tmp) / f"log{i}.parquet"
            os.symlink(log, p)
            logs.append(str(p))
        base = CLI + ["estimate"]
        t_seq = 0.0
        for i, p in enumerate(logs):
            rc, _, err, wall, _ = run_child(base + [p, "--mode", mode, "--sensors", sensors, "--quiet", "--out",
                                                    str(Path(tmp) / f"seq{i}.parquet")], env=env)
            if rc != 0:
                return {"failed": err.strip()[-120:]}
            t_seq += wall
        outdir = Path(tmp) / "par"
        rc, _, err, t_par, _ = run_child(base + logs + ["--mode", mode, "--sensors", sensors, "--quiet", "--jobs", "2",
                                                        "--out-dir", str(outdir)], env=env)
        if rc != 0:
            return {"failed": err.strip()[-120:]}
        return {"sequential_s": t_seq, "jobs2_s": t_par, "ratio": t_par / t_seq}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", help="markdown file to write the table to")
    ap.add_argument("--quick", action="store_true", help="small sizes (4,000 and 20,000 samples), 3 repeats")
    ap.add_argument("--sizes", default=None, help="comma-separated sample counts (default 73891,365000)")
    ap.add_argument("--repeats", type=int, default=None, help="runs per figure, median reported (default 5; quick 3)")
    ap.add_argument("--repeats-large", type=int, default=None,
                    help="runs per figure for the largest size (default: --repeats)")
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--per-sample-samples", type=int, default=None,
                    help="run the per-sample modes (dk, window) on the first N rows of each log only (their targets "
                         "are per-sample times; default: the whole log)")
    ap.add_argument("--sensors", default="sli")
    ap.add_argument("--errors", default="table3_gaussian")
    ap.add_argument("--baseline-rev", default=DEFAULT_BASELINE,
                    help=f"git revision whose package is the same-run baseline (default {DEFAULT_BASELINE}; 'none' to skip)")
    ap.add_argument("--rev", default=None,
                    help="measure the package as committed at this git revision (default: the working tree)")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds before a run is killed")
    ap.add_argument("--no-jobs", action="store_true", help="skip the 8-log --jobs 2 measurement")
    ap.add_argument("--jobs-samples", type=int, default=None,
                    help="samples per log of the --jobs 2 measurement (default 73891; quick: the smallest size)")
    ap.add_argument("--child", nargs=2, metavar=("MODE", "LOG"), help=argparse.SUPPRESS)
    ap.add_argument("--json", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args.child[0], args.child[1], args.sensors, args.json)
    if not args.out:
        ap.error("--out is required")
    sizes = [int(s) for s in (args.sizes or ("4000,20000" if args.quick else "73891,365000")).split(",")]
    repeats = args.repeats or (3 if args.quick else 5)
    repeats_large = args.repeats_large or repeats
    modes = [m for m in args.modes.split(",") if m]
    cur_env = dict(os.environ) if args.rev is None else revision_env(args.rev)
    base_env = None if args.baseline_rev == "none" else revision_env(args.baseline_rev)
    t_start = time.perf_counter()
    cur_desc = package_description() if args.rev is None else (
        f"the package at `{args.rev}` ({cur_env['CABLEPOSE_BENCH_REV'][:10]})")
    print(cur_desc, flush=True)

    rows = []
    for size in sizes:
        log = make_log(size, args.errors, 1)
        reps = repeats_large if size == max(sizes) else repeats
        model = measure("model", log, args.sensors, cur_env, reps, args.timeout)
        for mode in modes:
            n_run, mlog = size, log
            if mode in ("dk", "window") and args.per_sample_samples and args.per_sample_samples < size:
                n_run, mlog = args.per_sample_samples, prefix_log(log, args.per_sample_samples)
            if base_env:
                cur, base, pairs = measure_paired(mode, mlog, args.sensors, cur_env, base_env, reps, args.timeout)
            else:
                cur, base, pairs = measure(mode, mlog, args.sensors, cur_env, reps, args.timeout), None, {}
            rows.append((size, n_run, mode, cur, base, model, pairs))
            print(f"  {size} {mode}: {cur.get('seconds', cur.get('failed'))} s, baseline "
                  f"{None if base is None else base.get('seconds', base.get('failed'))}", flush=True)

    def cell(r, size, per_sample=False):
        if r is None:
            return "-", "-"
        if "failed" in r:
            return r["failed"], "-"
        t = f"{r['seconds']:.3f} s"
        if per_sample:
            t += f" ({1e6 * r['seconds'] / size:.2f} us/sample)"
        return t, f"{r['child_peak_mb']:.0f} MB"

    header = ["samples", "mode", "time (median)", "min-max", "peak RSS", "baseline time", "baseline peak RSS",
              "speed-up vs baseline", "paired speed-ups wall: median (range)", "paired speed-ups CPU: median (range)",
              "DK per sample mean / p99 ms (baseline)", "model eval (floor)"]
    table = []

    def paired(ratios):
        return f"{np.median(ratios):.2f}x ({min(ratios):.2f}-{max(ratios):.2f})" if ratios else ""

    for size, n_run, mode, cur, base, model, pairs in rows:
        ct, cm = cell(cur, n_run, True)
        bt, bm = cell(base, n_run, True)
        sp = ""
        if base and "seconds" in base and "seconds" in cur:
            sp = f"{base['seconds'] / cur['seconds']:.2f}x"
        per = ""
        if "per_sample_mean_ms" in cur:
            per = f"{cur['per_sample_mean_ms']:.3f} / {cur['per_sample_p99_ms']:.3f}"
            if base and "per_sample_mean_ms" in base:
                per += f" ({base['per_sample_mean_ms']:.3f} / {base['per_sample_p99_ms']:.3f})"
        spread = f"{cur['spread'][0]:.2f}-{cur['spread'][1]:.2f}" if "spread" in cur else ""
        table.append([size if n_run == size else f"{n_run} (first rows of {size})", mode, ct, spread, cm, bt, bm, sp,
                      paired(pairs.get("seconds")), paired(pairs.get("cpu_seconds")), per,
                      f"{model['seconds']:.3f} s" if "seconds" in model else model.get("failed", "")])

    extra = []
    h_cur = help_time(cur_env, repeats)
    h_base = help_time(base_env, repeats) if base_env else np.nan
    extra.append(f"- `cablepose --help`: {1e3 * h_cur:.0f} ms (baseline {1e3 * h_base:.0f} ms), "
                 f"median of {repeats}, process start included")
    if not args.no_jobs:
        if has_jobs(cur_env):
            jsize = args.jobs_samples or (min(sizes) if args.quick else 73891)
            j = jobs_bench(make_log(jsize, args.errors, 1), args.sensors, cur_env)
            if "failed" in j:
                extra.append(f"- 8 logs with `--jobs 2`: failed: `{j['failed']}`")
            else:
                extra.append(f"- 8 logs of {jsize} samples, dk: one after the other {j['sequential_s']:.1f} s, "
                             f"`--jobs 2` {j['jobs2_s']:.1f} s, ratio {j['ratio']:.2f} (target <= 0.6)")
        else:
            extra.append("- 8 logs with `--jobs 2`: `cablepose estimate` has no `--jobs` option yet")
    base_desc = "none" if base_env is None else f"the package at `{args.baseline_rev}` ({base_env['CABLEPOSE_BENCH_REV'][:10]})"
    text = "\n".join([
        f"# bench_all ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})", "",
        f"Measured: {cur_desc}", "",
        f"eq. 18 log, `{args.errors}` errors, seed 1, sensors `{args.sensors}`, default options of each mode "
        f"(smoothers with marginals). Median of {repeats} runs ({repeats_large} for {max(sizes)} samples), each in a "
        f"fresh process, the baseline's runs interleaved with these (paired speed-ups: baseline / now of each pair, "
        f"above 1 = faster now; CPU: the child's CPU seconds of the timed call, which vary less under load). "
        f"Baseline: {base_desc}. Timings taken on a shared 2-core machine under load "
        f"(other engineers' jobs running): rough. Total {time.perf_counter() - t_start:.0f} s.", "",
        f"Command: `python experiments/bench_all.py {' '.join(sys.argv[1:])}`", "",
        markdown_table(header, table), "", *extra, ""])
    Path(args.out).write_text(text)
    print(text)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
