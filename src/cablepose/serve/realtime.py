"""Process-level real-time settings of ``cablepose serve --realtime [PRIO]`` (and of its benchmark's
client and echo server, so that a comparison runs under the same scheduling).

- :func:`set_fifo`: the POSIX real-time scheduler, ``SCHED_FIFO`` at a priority (1-99), as a
  PREEMPT_RT lab runs its controller (``chrt -f PRIO``): the process runs as soon as its packet
  arrives instead of waiting for the normal scheduler's next slice. Needs root or
  ``CAP_SYS_NICE`` (or an ``rtprio`` limit in /etc/security/limits.conf).
- :func:`lock_memory`: ``mlockall(MCL_CURRENT | MCL_FUTURE)`` through the C library, so no page
  of the process is paged out and faulted back in the middle of a packet. Needs root,
  ``CAP_IPC_LOCK`` or a large enough ``memlock`` limit.

Each returns None when applied, else a one-line reason; :func:`apply` does both and never
raises: a setting the system refuses is a warning, not a dead server.

- :func:`watchdog`: the safety net real-time audio servers use (rtkit gives PipeWire and JACK
  the same): ``RLIMIT_RTTIME``, so that a real-time process that runs ``limit_s`` of CPU
  without sleeping gets ``SIGXCPU``, and a handler that takes it back to the normal scheduler
  (and says so once on stderr) instead of letting a runaway loop own a core.

``serve`` takes SCHED_FIFO by default where the system permits it (:func:`apply_default`: no
memory lock, which would keep the whole ~0.8 GB mapping resident; the normal scheduler,
reported on the ready line, where it is refused); ``--realtime [PRIO]`` asks for it explicitly,
with the memory locked, and warns when refused; ``--no-realtime`` opts out.

The shipped clients (examples/serve_client.py, the benchmark's client; examples/serve_client.c
does the same in C) schedule themselves as a 1 kHz controller runs, with the same options
(:func:`client_setup`): SCHED_FIFO at ``DEFAULT_PRIORITY`` by default where permitted, a one-line
notice and the normal scheduler where refused, ``--realtime [PRIO]`` (with the memory locked),
``--no-realtime``.
"""

from __future__ import annotations

import os

__all__ = ["DEFAULT_PRIORITY", "WATCHDOG_S", "set_fifo", "lock_memory", "apply", "apply_default", "watchdog",
           "rt_throttle", "client_setup", "normal_scheduler"]

#: ``--realtime`` without a value: below the kernel's interrupt threads of PREEMPT_RT (50) is too
#: low for a 1 kHz loop; 80 leaves 81-99 to the controller's own cycle and the watchdogs
DEFAULT_PRIORITY = 80
_MCL_CURRENT, _MCL_FUTURE = 1, 2  # Linux <sys/mman.h>
#: real-time CPU time without sleeping before the watchdog demotes the process (s): 200 packets' worth of a
#: 1 ms budget; rtkit's default for audio threads is the same order (200 ms)
WATCHDOG_S = 0.2


def set_fifo(priority: int) -> str | None:
    """This process under SCHED_FIFO at ``priority``; None, or why not."""
    if not hasattr(os, "sched_setscheduler") or not hasattr(os, "SCHED_FIFO"):
        return "this system has no POSIX real-time scheduler (os.sched_setscheduler)"
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not lo <= int(priority) <= hi:
        return f"priority {priority} is outside SCHED_FIFO's {lo}..{hi}"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
    except PermissionError:
        return "SCHED_FIFO is not permitted (needs root, CAP_SYS_NICE or an rtprio limit)"
    except OSError as exc:
        return f"SCHED_FIFO refused: {exc.strerror or exc}"
    return None


def lock_memory() -> str | None:
    """mlockall(MCL_CURRENT | MCL_FUTURE); None, or why not."""
    import ctypes  # here: `cablepose --help` loads this module for the default priority only
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name, use_errno=True)
        fn = libc.mlockall
    except (OSError, AttributeError):
        return "no mlockall in the C library"
    if fn(_MCL_CURRENT | _MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        return f"mlockall refused: {os.strerror(err)} (needs root, CAP_IPC_LOCK or a larger memlock limit)"
    return None


def apply(priority: int, lock: bool = True) -> tuple[list[str], list[str]]:
    """SCHED_FIFO at ``priority`` and (``lock``) the memory locked: (what was applied, warnings)."""
    done, warn = [], []
    why = set_fifo(priority)
    if why:
        warn.append(f"--realtime {priority}: {why}; running under the normal scheduler")
    else:
        done.append(f"SCHED_FIFO {priority}")
    if lock:
        why = lock_memory()
        if why:
            warn.append(f"--realtime: {why}; memory not locked")
        else:
            done.append("memory locked")
    return done, warn


def rt_throttle() -> tuple[int, int] | None:
    """The kernel's real-time throttling (runtime, period) in us (``kernel.sched_rt_runtime_us`` /
    ``sched_rt_period_us``), or None where it is off (-1) or unknown. A SCHED_FIFO process that
    never sleeps (``--busy-poll``) is stopped for period - runtime (50 ms of each second by
    default) once it has used its runtime."""
    try:
        with open("/proc/sys/kernel/sched_rt_runtime_us") as f:
            runtime = int(f.read())
        with open("/proc/sys/kernel/sched_rt_period_us") as f:
            period = int(f.read())
    except (OSError, ValueError):
        return None
    return None if runtime < 0 or runtime >= period else (runtime, period)


def apply_default(priority: int = DEFAULT_PRIORITY, busy_poll: bool = False) -> tuple[str, bool]:
    """The default scheduling of ``serve`` (no ``--realtime``, no ``--no-realtime``): SCHED_FIFO at
    ``priority`` where the system permits it, without locking memory and with the
    :func:`watchdog`; else the normal scheduler. Never warns: returns (the description for the
    ready line, whether SCHED_FIFO was taken). Not with ``busy_poll``: a real-time process that
    never sleeps is stopped by the kernel's throttling (50 ms of every second by default) and
    would be demoted by the watchdog."""
    kept = _caller_policy()  # started under a real-time policy already (chrt, a launcher): the caller's choice
    if kept:
        return f"{kept} (set by the caller, kept)", True
    if busy_poll:
        return "normal scheduler (--busy-poll: SCHED_FIFO only with --realtime)", False
    why = set_fifo(priority)
    if why:
        return f"normal scheduler ({why}; --realtime to be warned, --no-realtime to skip the attempt)", False
    dog = watchdog()
    return f"SCHED_FIFO {priority} (default where permitted; --no-realtime: normal scheduler)" + (
        f", {dog}" if dog else ""), True


_demoted: list = []  # the watchdog's demotions (one entry each)


def watchdog(limit_s: float = WATCHDOG_S, stream=None, who: str = "cablepose serve") -> str | None:
    """``RLIMIT_RTTIME`` at ``limit_s`` (soft; the hard limit kept) and a ``SIGXCPU`` handler that
    puts the process back under the normal scheduler and writes one line to ``stream`` (stderr),
    starting with ``who``.
    Returns its description, or None where the system has no such limit or refuses it."""
    import signal
    import sys

    try:
        import resource

        limit = getattr(resource, "RLIMIT_RTTIME", None)
        if limit is None or not hasattr(signal, "SIGXCPU"):
            return None
        _, hard = resource.getrlimit(limit)
        soft = int(limit_s * 1e6)
        if hard != resource.RLIM_INFINITY:
            soft = min(soft, hard)
        resource.setrlimit(limit, (soft, hard))
    except (ImportError, OSError, ValueError):
        return None
    out = stream

    def demote(signum, frame):  # noqa: ARG001 - signal handler API
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass
        _demoted.append(signum)
        if len(_demoted) == 1:
            print(f"{who}: warning: ran {soft / 1e6:g} s of CPU under SCHED_FIFO without sleeping: back to "
                  "the normal scheduler", file=out or sys.stderr, flush=True)

    signal.signal(signal.SIGXCPU, demote)
    return f"watchdog {soft / 1e6:g} s"


def _caller_policy() -> str | None:
    """'SCHED_FIFO PRIO' / 'SCHED_RR PRIO' when this process was started under a real-time policy, else None."""
    try:
        policy = os.sched_getscheduler(0)
        if policy in (getattr(os, "SCHED_FIFO", -1), getattr(os, "SCHED_RR", -1)):
            name = "SCHED_FIFO" if policy == os.SCHED_FIFO else "SCHED_RR"
            return f"{name} {os.sched_getparam(0).sched_priority}"
    except (AttributeError, OSError):
        pass
    return None


def client_setup(realtime: int | None = None, no_realtime: bool = False, who: str = "client",
                 stream=None) -> str:
    """The scheduling of a shipped client of ``serve``, with serve's options: a 1 kHz controller
    on Linux runs as a real-time task, so by default (neither option) SCHED_FIFO at
    :data:`DEFAULT_PRIORITY` where the system permits it, without the memory lock and with the
    :func:`watchdog`; where it is refused, one notice line on ``stream`` (stderr) and the normal
    scheduler. ``realtime`` = PRIO (``--realtime [PRIO]``): SCHED_FIFO at PRIO with the memory
    locked, a warning line for each refusal. ``no_realtime``: the normal scheduler, no attempt.
    A real-time policy the process was started under (chrt) is kept. Never raises; returns the
    description (e.g. for the client's summary line)."""
    import sys

    out = stream or sys.stderr
    if no_realtime:
        return "normal scheduler (--no-realtime)"
    if realtime is None:
        kept = _caller_policy()
        if kept:
            return f"{kept} (set by the caller, kept)"
        why = set_fifo(DEFAULT_PRIORITY)
        if why:
            print(f"{who}: notice: {why}; running under the normal scheduler (--no-realtime to skip the attempt)",
                  file=out, flush=True)
            return "normal scheduler"
        dog = watchdog(stream=out, who=who)
        return f"SCHED_FIFO {DEFAULT_PRIORITY} (default where permitted)" + (f", {dog}" if dog else "")
    done, warn = apply(int(realtime))
    for w in warn:
        print(f"{who}: warning: {w}", file=out, flush=True)
    if done and done[0].startswith("SCHED_FIFO"):
        dog = watchdog(stream=out, who=who)
        if dog:
            done.append(dog)
    return ", ".join(done) if done else "normal scheduler"


def normal_scheduler() -> None:
    """Back under the normal scheduler (SCHED_OTHER), e.g. a client after its real-time loop, before
    it writes its results (work the watchdog would otherwise count); nothing where already there."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
