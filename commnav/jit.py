"""The one-time numba compile notice: CommNav's kernels (`cache=True`) are compiled on their first use
on a machine (several seconds of CPU, which made a first run look many times slower than the next one)
and loaded from numba's on-disk cache afterwards.

Importing this module (every module that holds kernels does) installs a numba event listener that prints
`COMPILE_NOTICE` to stderr once per process, at the first real compile of a CommNav kernel. A kernel
loaded from the cache fires no compile event, so a warm cache prints nothing.
"""

from __future__ import annotations

import sys

from numba.core import event

#: What a user sees when the cache is cold.
COMPILE_NOTICE = "compiling kernels (once per machine): later runs load them from numba's cache"
#: Kernels of these packages announce their compile (a user's own numba functions stay silent).
_PACKAGE_PREFIX = "commnav."


class CompileNotice(event.Listener):
    """Prints COMPILE_NOTICE at the first compile of a CommNav kernel in this process, then never again."""

    def __init__(self):
        self.announced = False

    def on_start(self, ev: event.Event) -> None:
        if self.announced:
            return
        dispatcher = (ev.data or {}).get("dispatcher")
        module = getattr(getattr(dispatcher, "py_func", None), "__module__", "") or ""
        if module.startswith(_PACKAGE_PREFIX):
            self.announced = True
            print(COMPILE_NOTICE, file=sys.stderr, flush=True)

    def on_end(self, ev: event.Event) -> None:
        pass


#: The process's listener (module import runs once, so it is registered once).
NOTICE = CompileNotice()
event.register("numba:compile", NOTICE)
