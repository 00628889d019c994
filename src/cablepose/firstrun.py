"""First run: say "compiling kernels (first run only)" before numba compiles anything.

numba compiles a kernel at its first call and keeps the machine code in its on-disk cache
(``cache=True``; folder ``NUMBA_CACHE_DIR`` or ``__pycache__`` beside the module). A fresh
install compiles every kernel a mode needs once: tens of seconds with nothing to show.
:func:`compile_notice` listens to numba's ``numba:compile`` event, which fires only on a real
compile (a cache hit does not), and calls ``say`` once, before the first compile starts.
Standard library and (optionally) numba only: the lowest layer.
"""

from __future__ import annotations

import contextlib
from typing import Callable, Iterator

__all__ = ["COMPILING", "compile_notice"]

COMPILING = "compiling kernels (first run only)"


@contextlib.contextmanager
def compile_notice(say: Callable[[str], None], message: str = COMPILING) -> Iterator[list[bool]]:
    """Within the block, ``say(message)`` once when numba starts its first compile. Yields a
    one-item list that is ``[True]`` once a compile has started."""
    fired = [False]
    try:
        from numba.core import event  # optional heavy dependency
    except ImportError:  # pragma: no cover - numba is optional
        yield fired
        return

    class _Listener(event.Listener):
        def on_start(self, ev) -> None:
            if not fired[0]:
                fired[0] = True
                say(message)

        def on_end(self, ev) -> None:
            pass

    listener = _Listener()
    event.register("numba:compile", listener)
    try:
        yield fired
    finally:
        event.unregister("numba:compile", listener)
