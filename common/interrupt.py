"""Ctrl-C that waits for a safe point: long loops (a training step, an optimizer update) must not stop halfway."""

from __future__ import annotations

import signal
import sys
import threading


class DeferredInterrupt:
    """Within the block, the first SIGINT only sets `requested` (the loop finishes its step, saves and stops);
    a second one interrupts at once. Outside the main thread, signals cannot be caught: a no-op."""

    def __init__(self):
        self.requested = False
        self._previous = None

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print("\ninterrupt: stopping after this step (Ctrl-C again to stop at once)", file=sys.stderr, flush=True)

    def __enter__(self) -> "DeferredInterrupt":
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
