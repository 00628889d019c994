"""``cablepose serve``: a long-running estimator answering measurement packets with poses.

UDP (binary packets, bound to 127.0.0.1 unless ``--listen``) or JSON lines on stdin/stdout
(``--transport stdio``). The estimator options are those of ``estimate`` (robot file, sensor set,
calibration file, termination, plausibility and fault gate); :func:`serve_settings` is the one
adapter from the parsed options to :class:`cablepose.serve.estimator.ServeSettings`. Packets and
rules: docs/serve.md. SIGTERM / Ctrl-C stop the loop; the counters go to stderr.
"""

from __future__ import annotations

import math
import sys

from cablepose.cli.common import (
    ConfigError,
    add_termination_options,
    finite_float,
    nonnegative_float,
    positive_float,
    positive_int,
)
from cablepose.serve.realtime import DEFAULT_PRIORITY

DEFAULT_PORT = 5710  # the client's default too (cablepose.serve.client.DEFAULT_PORT)
_DELAY_KEYS = ("lengths", "swivels", "attitude")


def _delays(text: str) -> dict:
    """``attitude=10,swivels=0`` (ms) -> {key: seconds}."""
    import argparse

    out = {}
    for part in str(text).split(","):
        if not part.strip():
            continue
        key, sep, val = part.partition("=")
        key = key.strip()
        if not sep or key not in _DELAY_KEYS:
            raise argparse.ArgumentTypeError(f"{part!r}: expected KEY=MS with KEY one of {', '.join(_DELAY_KEYS)}")
        try:
            ms = float(val)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{part!r}: {val!r} is not a number of milliseconds") from None
        if not (math.isfinite(ms) and ms >= 0):
            raise argparse.ArgumentTypeError(f"{part!r}: a delay is a finite number of ms >= 0")
        out[key] = ms / 1000.0
    return out


def serve_settings(args, robot):
    """The adapter: parsed ``serve`` options (the ``estimate`` option names) -> ServeSettings,
    through the run configuration (:class:`cablepose.config.Config`) and the pipeline's own
    helpers, so serve and ``estimate`` read their shared options the same way."""
    from cablepose import pipeline
    from cablepose.config import OPTION_SECTION, Config
    from cablepose.serve.estimator import ServeSettings
    config = Config.from_mapping({k: v for k, v in vars(args).items() if k in OPTION_SECTION}, where="")
    if config.trust.statics == "on":  # auto: serve has no statics rows, as off
        raise ConfigError("--statics: not supported by serve yet (the stream's honest std has no statics rows)")
    if getattr(config.trust, "slack", False):
        raise ConfigError("--slack: protocol version 1 carries no tensions (StreamEstimator.step(tensions_n=...) "
                          "applies the rule from Python)")
    term = pipeline.termination(config, robot)
    dk = pipeline.dk_params(config, robot)  # the DK settings estimate uses (plausibility, faults, loss)
    cal = None
    delays = [0.0, 0.0, 0.0]
    if config.calibration.calibration:
        from cablepose.calibration import read_calibration
        from cablepose.calibration.params import group_slices

        cal = read_calibration(config.calibration.calibration, robot)
        sl = group_slices(robot.n_cables)
        delays[1] = float(cal.value[sl["swivel_delay"]][0])
        delays[2] = float(cal.value[sl["imu_delay"]][0])
    for k, v in (args.delay_ms or {}).items():
        delays[_DELAY_KEYS.index(k)] = v
    if any(d < 0 for d in delays):
        raise ConfigError(f"--calibration {args.calibration}: a negative stream delay ({delays}) cannot be "
                          "compensated causally; override it with --delay-ms")
    return ServeSettings(
        termination=term, sensors=pipeline.sensors_for(robot, config.input.sensors), initial=pipeline.initial_guess(config),
        plausibility=dk.plausibility, faults=dk.faults, loss=dk.loss or "none",
        std_inflation=not config.trust.no_std_inflation, calibration=cal,
        delays_s=tuple(delays), hold_s=None if args.hold_ms is None else args.hold_ms / 1000.0,
        compensate=not args.no_compensation,
        history_s=args.history_ms / 1000.0, budget_s=args.budget_ms / 1000.0, mode=config.mode,
        lag_s=config.window.lag, latency_prior=bool(getattr(args, "latency_prior", False)))


def _warm_up(est, robot) -> None:  # noqa: ARG001 - kept for scripts that call it
    """Compile and exercise every per-sample path before the first packet
    (:meth:`~cablepose.serve.estimator.StreamEstimator.warm_up`), then reset."""
    est.warm_up()


def _hold(text: str):
    """``--hold-ms``: ``auto`` -> None (each stream's own period), else milliseconds >= 0."""
    if str(text).strip().lower() == "auto":
        return None
    return nonnegative_float(text)


def _priority(text: str) -> int:
    """``--realtime PRIO``: a SCHED_FIFO priority 1-99."""
    import argparse

    try:
        prio = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a SCHED_FIFO priority 1-99, e.g. 80") from None
    if not 1 <= prio <= 99:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a SCHED_FIFO priority 1-99, e.g. 80")
    return prio


def _cpus(text: str) -> set:
    """``0`` or ``0,1`` -> {0, 1} (CPU numbers for ``os.sched_setaffinity``)."""
    import argparse

    try:
        cpus = {int(c) for c in str(text).split(",") if c.strip()}
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected CPU numbers separated by commas, e.g. 1") from None
    if not cpus or min(cpus) < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected CPU numbers >= 0, e.g. 1")
    return cpus


def _realtime_setup(args) -> str:
    """The process-level options, applied after the warm-up: CPU affinity and the cyclic GC.
    Returns their description for the start-up line."""
    import gc
    import os

    done = []
    if args.cpu is not None:
        try:
            os.sched_setaffinity(0, args.cpu)
        except (OSError, AttributeError, ValueError) as exc:
            raise ConfigError(f"--cpu {','.join(map(str, sorted(args.cpu)))}: cannot pin the process: {exc}") from None
        done.append(f"cpu {','.join(map(str, sorted(args.cpu)))}")
    gc.collect()
    if args.gc == "freeze":  # what exists now is never scanned again: a collection stays short
        gc.freeze()
    elif args.gc == "off":
        gc.disable()
    done.append(f"gc {args.gc}")
    if args.busy_poll:
        done.append("busy poll")
    # last: the warm-up and the collection ran under the normal scheduler
    if args.realtime is not None:  # asked for: SCHED_FIFO and the memory locked, a warning for what is refused
        from cablepose.serve.realtime import apply, rt_throttle, watchdog

        applied, warnings = apply(args.realtime)
        fifo = bool(applied) and applied[0].startswith("SCHED_FIFO")
        throttle = rt_throttle() if args.busy_poll and fifo else None
        if throttle is not None:  # measured: p99 41 ms (docs/serve.md, "Real time")
            warnings.append(f"--busy-poll under SCHED_FIFO: the kernel stops a spinning real-time process for "
                            f"{(throttle[1] - throttle[0]) / 1000:g} ms of every {throttle[1] / 1e6:g} s "
                            f"(kernel.sched_rt_runtime_us {throttle[0]}); lift it (-1) or drop --busy-poll")
        for w in warnings:
            print(f"cablepose serve: warning: {w}", file=sys.stderr, flush=True)
        done.extend(applied)
        dog = watchdog() if fifo and not args.busy_poll else None  # a spinning loop never sleeps: no watchdog
        if dog:
            done.append(dog)
    elif getattr(args, "no_realtime", False):
        done.append("normal scheduler (--no-realtime)")
    else:  # the default: SCHED_FIFO where permitted, reported on the ready line either way, never a warning
        from cablepose.serve.realtime import DEFAULT_PRIORITY, apply_default

        done.append(apply_default(DEFAULT_PRIORITY, busy_poll=args.busy_poll)[0])
    return ", ".join(done)


def cmd_serve(args) -> int:
    from cablepose.models.robot import load_robot
    from cablepose.serve.estimator import StreamEstimator
    from cablepose.serve.server import Server, StopFlag, serve_lines, serve_udp

    robot = load_robot(args.robot)
    settings = serve_settings(args, robot)
    est = StreamEstimator(robot, settings)
    sock = None
    if args.transport == "udp":  # bound before the warm-up: packets sent meanwhile wait in the socket
        import socket

        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)  # bursts wait, not drop (capped by the OS)
        try:
            sock.bind((args.listen, args.port))
        except OSError as exc:
            sock.close()
            raise ConfigError(f"--listen {args.listen} --port {args.port}: cannot bind: {exc.strerror}") from None
    _warm_up(est, robot)
    rt = _realtime_setup(args)
    server = Server(est, late_s=args.late_ms / 1000.0)
    stop = StopFlag()
    stop.install()
    desc = (f"{args.mode}, sensors {settings.sensors}, budget {args.budget_ms:g} ms, delays "
            f"{', '.join(f'{k} {1e3 * d:g} ms' for k, d in zip(_DELAY_KEYS, settings.delays_s))}, "
            f"hold {'auto' if args.hold_ms is None else f'{args.hold_ms:g} ms'}, {rt})")
    try:
        if args.transport == "stdio":
            print(f"cablepose serve: ready, reading JSON lines on stdin ({desc})", file=sys.stderr, flush=True)
            serve_lines(server, sys.stdin, sys.stdout, stop=stop, max_packets=args.max_packets)
        else:
            host, port = sock.getsockname()[:2]
            print(f"cablepose serve: ready, listening on udp {host}:{port} ({desc})", file=sys.stderr, flush=True)
            try:
                serve_udp(server, sock, stop=stop, duration_s=args.duration, max_packets=args.max_packets,
                          idle_timeout_s=args.idle_timeout, busy_poll=args.busy_poll)
            finally:
                sock.close()
    except KeyboardInterrupt:  # a second Ctrl-C inside a handler-less section
        pass
    why = f" (signal {stop.signal})" if stop.signal is not None else ""
    print(server.counters.line() + why, file=sys.stderr, flush=True)
    return 0


def add_parser(sub) -> None:
    from cablepose.cli.estimate import add_trust_options

    e = sub.add_parser(
        "serve", help="answer measurement packets with poses in real time (UDP or JSON lines)",
        description="A long-running estimator: each measurement packet (UDP, or a JSON line on stdin) is answered "
                    "with the pose, its covariance, status and flags. Packets and rules: docs/serve.md. "
                    "The estimator options are those of 'estimate'. SIGTERM or Ctrl-C stop it and print the counters.")
    e.add_argument("--robot", default=None, help="robot TOML file (default: the shipped 4-cable prototype)")
    e.add_argument("--sensors", default=None,
                   help="sensor set: letters s (swivel angles), l (cable lengths), i (IMU attitude); default: the robot's (sli with swivel pulleys, li with plain anchors only)")
    e.add_argument("--mode", default="dk", choices=["dk", "window"],
                   help="dk: per-sample DK warm-started from the last sample (default); window: fixed-lag window "
                        "smoother, the filtered estimate of each new sample")
    e.add_argument("--lag", type=positive_float, default=0.2, help="window: lag in seconds (default 0.2)")
    e.add_argument("--initial-xyz-m", type=finite_float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="first-sample guess position in m (default the paper's zeta_0: 0.5037 -0.5520 0.5155)")
    e.add_argument("--initial-rpy-deg", type=finite_float, nargs=3, default=None, metavar=("ROLL", "PITCH", "YAW"),
                   help="first-sample guess attitude in degrees (default the paper's zeta_0: -10.26 -10.07 0.51)")
    e.add_argument("--calibration", default=None, metavar="CAL.toml",
                   help="calibration file from 'cablepose calibrate': offsets, winch scales and AHRS mounting are "
                        "removed from every packet; its stream latencies become the delays (--delay-ms overrides)")
    g = e.add_argument_group("transport")
    g.add_argument("--transport", choices=["udp", "stdio"], default="udp",
                   help="udp: binary packets (default); stdio: JSON lines on stdin, replies on stdout")
    g.add_argument("--listen", default="127.0.0.1", metavar="HOST",
                   help="udp: address to bind (default 127.0.0.1, this machine only)")
    g.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"udp: port (default {DEFAULT_PORT}; 0: any free)")
    g.add_argument("--duration", type=positive_float, default=None, metavar="S", help="stop after S seconds")
    g.add_argument("--max-packets", type=positive_int, default=None, help="stop after this many packets")
    g.add_argument("--idle-timeout", type=positive_float, default=None, metavar="S",
                   help="udp: stop after S seconds without a packet")
    g = e.add_argument_group("real time")
    g.add_argument("--budget-ms", type=positive_float, default=0.8,
                   help="time budget per packet, receipt to reply (default 0.8 ms): iterations are cut to it and the "
                        "reply says so (status budget_exceeded, flag budget)")
    g.add_argument("--delay-ms", type=_delays, default=None, metavar="KEY=MS,...",
                   help="latency of each stream (lengths, swivels, attitude), e.g. attitude=10: a reading describes "
                        "t minus its delay (default: the calibration file's, else 0)")
    g.add_argument("--hold-ms", type=_hold, default=None, metavar="MS|auto",
                   help="use a stream's last reading for up to this long when a packet lacks it, moved in time by "
                        "the motion model, its sigma grown by the model's error over its age (default auto: 1.5 "
                        "times each stream's own period, learnt from the stream; a stream slower than 75 Hz is not "
                        "held; 0: a missing reading is missing, as in 'estimate')")
    g.add_argument("--latency-prior", action="store_true",
                   help="count an undeclared AHRS latency (the robot file's attitude_latency_std_ms) in a held "
                        "attitude's sigma: fewer confident-wrong rows on fast motion, fewer precise solutions and a "
                        "larger error (docs/serve.md); default off")
    g.add_argument("--no-compensation", action="store_true",
                   help="use delayed and held readings as they arrive (no motion-model correction, no prediction)")
    g.add_argument("--history-ms", type=positive_float, default=60.0,
                   help="the motion model (constant velocity) of the compensation and prediction is fitted to the "
                        "poses of the last HISTORY_MS (default 60; at least 3x delay plus hold, or it can run away)")
    g.add_argument("--late-ms", type=positive_float, default=20.0,
                   help="a packet whose transit exceeds the shortest seen by more than this is flagged late "
                        "(default 20 ms)")
    g.add_argument("--gc", choices=["freeze", "on", "off"], default="freeze",
                   help="cyclic garbage collector while serving: freeze (default: collect and freeze what the "
                        "start-up made, so a collection only scans new objects), on, off")
    g.add_argument("--busy-poll", action="store_true",
                   help="udp: spin on the socket instead of sleeping until a packet comes (a core at 100%%, no "
                        "wake-up latency)")
    g.add_argument("--cpu", type=_cpus, default=None, metavar="N[,N...]",
                   help="pin the process to these CPUs (os.sched_setaffinity), e.g. 1")
    rt = g.add_mutually_exclusive_group()
    rt.add_argument("--realtime", type=_priority, nargs="?", const=DEFAULT_PRIORITY, default=None, metavar="PRIO",
                    help="after the warm-up, run under the real-time scheduler SCHED_FIFO at PRIO (1-99; without a "
                         f"value {DEFAULT_PRIORITY}) with the memory locked (mlockall), as controllers run under "
                         "PREEMPT_RT; needs root or CAP_SYS_NICE / CAP_IPC_LOCK, else a one-line warning and the "
                         f"normal scheduler. Default (neither option): SCHED_FIFO {DEFAULT_PRIORITY} without the "
                         "memory lock where the system permits it, else the normal scheduler, said on the ready "
                         "line; not with --busy-poll. Under SCHED_FIFO, 0.2 s of CPU without sleeping puts serve "
                         "back under the normal scheduler (RLIMIT_RTTIME)")
    rt.add_argument("--no-realtime", action="store_true",
                    help="stay under the normal scheduler (no SCHED_FIFO attempt)")
    add_termination_options(e)
    add_trust_options(e)
    e.set_defaults(func=cmd_serve)
