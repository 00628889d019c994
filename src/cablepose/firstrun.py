"""First run: say "compiling kernels (first run only)" before numba compiles anything.

numba compiles a kernel at its first call and keeps the machine code in its on-disk cache
(``cache=True``; folder ``NUMBA_CACHE_DIR`` or ``__pycache__`` beside the module). A fresh
install compiles every kernel a mode needs once: tens of seconds with nothing to show.
:func:`compile_notice` listens to numba's ``numba:compile`` event, which fires only on a real
compile (a cache hit does not), and calls ``say`` once, before the first compile starts.
:func:`warm_marker` names a file beside numba's cache that says a mode's kernels were compiled
for the current sources, so the pipeline can compile them on a few rows first (a warm-up) and
start the progress clock after it. Standard library and (optionally) numba only: the lowest
layer.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import threading
import time
from pathlib import Path
from typing import Callable, Iterator

__all__ = ["COMPILING", "compile_notice", "ticker", "heartbeat", "is_terminal", "warm_marker", "is_warm", "mark_warm"]

COMPILING = "compiling kernels (first run only)"

#: ``[True]``: at the end of each outermost compile, collect the garbage and freeze what is
#: left (``gc.freeze()``), so later full collections do not walk numba's compiled-function
#: records again. Only a process that is the command's own sets it (the command line's
#: ``load_solvers``): a program that imports cablepose keeps its collector.
FREEZE_AFTER_COMPILE = [False]


@contextlib.contextmanager
def compile_notice(say: Callable[[str], None], message: str = COMPILING,
                   every_s: float = 1.0) -> Iterator[list[bool]]:
    """Within the block, ``say(message)`` once when numba starts its first compile, and while
    any compile runs, ``say(f"{message}: {n} s\\r")`` every ``every_s`` seconds (the elapsed
    compile time of this block): a compile is never silent, wherever it happens. Yields a
    one-item list that is ``[True]`` once a compile has started.

    A compile runs with Python's garbage collector on, even inside a loop that turned it off
    (``gc.disable()`` in a solver's hot loop, whose first call compiles): numba's compiler makes
    over a million cyclic objects per kernel, and collecting them all at once when the loop
    ends held the GIL (no tick, no heartbeat) for 2.2 s under load. The collector's state is
    restored when the compile ends. With :data:`FREEZE_AFTER_COMPILE`, each outermost compile
    ends with a collection and ``gc.freeze()``."""
    fired = [False]
    try:
        from numba.core import event  # optional heavy dependency
    except ImportError:  # pragma: no cover - numba is optional
        yield fired
        return
    import gc

    lock = threading.Lock()
    state = {"depth": 0, "spent": 0.0, "since": 0.0, "gc_off": False}
    wake = threading.Event()
    done = threading.Event()

    def compiling_for() -> float:
        return state["spent"] + (time.perf_counter() - state["since"] if state["depth"] else 0.0)

    def tick() -> None:
        while not done.is_set():
            wake.wait()
            while not done.wait(every_s):
                with lock:
                    if not state["depth"]:
                        wake.clear()
                        break
                    seconds = compiling_for()
                say(f"{message}: {seconds:.0f} s\r")

    class _Listener(event.Listener):
        def on_start(self, ev) -> None:
            with lock:
                if not fired[0]:
                    fired[0] = True
                    say(message)
                state["depth"] += 1
                if state["depth"] == 1:
                    state["since"] = time.perf_counter()
                    state["gc_off"] = not gc.isenabled()
                    if state["gc_off"]:
                        gc.enable()
                    wake.set()

        def on_end(self, ev) -> None:
            with lock:
                state["depth"] = max(0, state["depth"] - 1)
                if not state["depth"]:
                    state["spent"] += time.perf_counter() - state["since"]
                    if FREEZE_AFTER_COMPILE[0]:
                        # the collection holds the GIL (no tick during it): say so just before
                        say(f"{message}: {state['spent']:.0f} s\r")
                        gc.collect()
                        gc.freeze()
                    if state["gc_off"]:
                        gc.disable()
                        state["gc_off"] = False

    listener = _Listener()
    thread = threading.Thread(target=tick, name="cablepose-compile-ticker", daemon=True)
    thread.start()
    event.register("numba:compile", listener)
    try:
        yield fired
    finally:
        event.unregister("numba:compile", listener)
        done.set()
        wake.set()
        thread.join()
        if state["spent"] >= every_s:
            say(f"{message}: {state['spent']:.0f} s in all")


@contextlib.contextmanager
def ticker(say: Callable[[str], None], message: str = COMPILING, every_s: float = 1.0) -> Iterator[None]:
    """Within the block, ``say(f"{message}: {n} s\\r")`` every ``every_s`` seconds from a
    background thread (numba compiles in Python, so the thread gets its turns): a long compile
    is never silent. The first tick comes after ``every_s``; a short block says nothing."""

    stop = threading.Event()
    t0 = time.perf_counter()

    def run() -> None:
        while not stop.wait(every_s):
            say(f"{message}: {time.perf_counter() - t0:.0f} s\r")

    th = threading.Thread(target=run, name="cablepose-compile-ticker", daemon=True)
    th.start()
    try:
        yield
    finally:
        stop.set()
        th.join()
        if time.perf_counter() - t0 >= every_s:
            say(f"{message}: done in {time.perf_counter() - t0:.0f} s")


class _Watched:
    """A text stream that notes the time of its last write (the heartbeat's silence clock)."""

    def __init__(self, stream, last: list[float]):
        self._stream, self._last = stream, last

    def write(self, text):
        if text:
            self._last[0] = time.perf_counter()
        return self._stream.write(text)

    def __getattr__(self, name):
        return getattr(self._stream, name)


#: the heartbeat's interval on a terminal (a ``\r``-rewritten line) and its first and longest
#: interval into a file or pipe (full lines, the interval doubling: 2, 4, 8, 10, 10 ... s)
TTY_EVERY_S = 0.25
FILE_FIRST_S = 2.0
FILE_MAX_S = 10.0


def is_terminal(stream) -> bool:
    """True when ``stream`` is an interactive terminal (a ``\r`` line rewrites itself there)."""
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):  # a closed or replaced stream
        return False


@contextlib.contextmanager
def heartbeat(say: Callable[[str], None], every_s: float | None = None, *, tty: bool | None = None,
              pending: str = "") -> Iterator[Callable[[str], None]]:
    """A run that always shows it is alive: yields a ``say`` that remembers the current stage
    (its last line) and calls ``say`` with it. While nothing at all is written to stdout or
    stderr (no stage line, no progress bar, no compile tick), a background thread speaks for the
    stage:

    - on a terminal (``tty``; default: stderr is one) every ``every_s`` (default
      :data:`TTY_EVERY_S`) as ``f"{stage}: {n} s\r"``, one line rewritten in place; before the
      first stage the ``pending`` text (e.g. "starting"), shown at once: the first output comes
      before any heavy import;
    - into a file or a pipe as sparse full lines ``f"{stage}: still working ({n} s)"``, after
      ``every_s`` (default :data:`FILE_FIRST_S`) of silence and then at doubling intervals up to
      :data:`FILE_MAX_S`; nothing for the pending text (a refused input stays one line).

    The returned ``say`` also has ``say.pending(text)``: replace the pending text (a terminal's
    transient status, e.g. "loading GTSAM" before a long import). Imports, reading a log, a solve
    without a bar, writing the table: each shows it is alive. stdout and stderr are watched
    (wrapped) within the block and restored after it. The thread needs the GIL: a C call that
    holds it (an extension module's initialization) is announced by its caller."""
    import sys

    out, err = sys.stdout, sys.stderr
    tty = is_terminal(err) if tty is None else tty
    first = every_s if every_s is not None else (TTY_EVERY_S if tty else FILE_FIRST_S)
    last = [time.perf_counter()]
    stage = {"text": "", "since": last[0], "pending": pending, "next": first}
    sys.stdout, sys.stderr = _Watched(out, last), _Watched(err, last)
    stop = threading.Event()

    def stage_say(msg: str) -> None:
        if not msg.endswith("\r"):
            stage["text"], stage["since"], stage["next"] = msg.rstrip("\n"), time.perf_counter(), first
        say(msg)

    def set_pending(text: str) -> None:
        stage["pending"] = text
        if tty and not stage["text"] and text:
            say(f"{text}\r")

    stage_say.pending = set_pending  # type: ignore[attr-defined]

    def run() -> None:
        while not stop.wait(min(0.1, first / 4)):
            now = time.perf_counter()
            if now - last[0] < stage["next"]:
                continue
            if stage["text"]:
                seconds = now - stage["since"]
                if tty:
                    say(f"{stage['text']}: {seconds:.1f} s\r")
                else:
                    say(f"{stage['text']}: still working ({seconds:.0f} s)")
                    stage["next"] = min(2 * stage["next"], max(FILE_MAX_S, first))
            elif tty and stage["pending"]:
                say(f"{stage['pending']}: {now - stage['since']:.1f} s\r")
            last[0] = now

    if tty and pending:
        say(f"{pending}\r")
    th = threading.Thread(target=run, name="cablepose-heartbeat", daemon=True)
    th.start()
    try:
        yield stage_say
    finally:
        stop.set()
        th.join()
        sys.stdout, sys.stderr = out, err


def _marker_dir(module_file: str) -> Path:
    """Where numba keeps its cache for a module: ``NUMBA_CACHE_DIR``, else ``__pycache__`` beside it."""
    root = os.environ.get("NUMBA_CACHE_DIR")
    return Path(root) if root else Path(module_file).parent / "__pycache__"


def warm_marker(key: str, module_files) -> Path:
    """The file that says the kernels of ``key`` (a mode) were compiled and cached for these
    module sources: its name hashes the key, the numba version and each file's path and mtime,
    so an edited kernel or another numba makes it stale (a warm-up runs again)."""
    try:
        import numba  # optional heavy dependency

        nb = numba.__version__
    except ImportError:  # pragma: no cover
        nb = "none"
    h = hashlib.sha256(f"{key}|{nb}".encode())
    for f in sorted(module_files):
        try:
            h.update(f"{f}|{os.stat(f).st_mtime_ns}".encode())
        except OSError:
            h.update(f"{f}|missing".encode())
    files = sorted(module_files)
    return _marker_dir(files[0] if files else __file__) / f"cablepose-warm-{key}-{h.hexdigest()[:16]}"


def is_warm(marker: Path) -> bool:
    return marker.exists()


def mark_warm(marker: Path) -> None:
    """Record that the kernels are cached (best effort: a read-only cache folder just means the
    next run warms up again)."""
    try:
        marker.parent.mkdir(parents=True, exist_ok=True)
        marker.touch()
    except OSError:
        pass
