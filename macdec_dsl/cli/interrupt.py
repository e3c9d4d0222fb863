"""Ctrl-C during planning: the first asks the planner to finish early, the second aborts.

The first SIGINT sets the planners' stop request (:mod:`macdec_dsl.stop`): the
planner finishes the best complete policy it can at once, the command writes it (marked
``interrupted``) and exits with :data:`EXIT_INTERRUPTED`. A second SIGINT raises
KeyboardInterrupt as usual: nothing is written (outputs are written atomically)."""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

EXIT_INTERRUPTED = 130  # 128 + SIGINT, as shells report a process stopped by Ctrl-C


@contextmanager
def finish_early_on_ctrl_c(quiet: bool = False) -> Iterator[None]:
    from ..stop import clear_stop, request_stop, stop_requested

    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be set from the main thread
        return
    clear_stop()

    def handler(signum: int, frame: FrameType | None) -> None:
        if stop_requested():
            raise KeyboardInterrupt
        request_stop()
        if not quiet:
            print(
                "\nmacdec: interrupted: finishing the best complete policy found so far "
                "(Ctrl-C again to abort without writing it)",
                file=sys.stderr,
                flush=True,
            )

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
