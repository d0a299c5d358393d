"""Stop signals for long loops: SIGTERM (a cluster's time limit, ``kill PID``) and SIGINT (Ctrl-C).

Both trainers (agents and image encoders) route these to a handler of their own that lets the update in
progress finish, so that the checkpoint they save then resumes the run exactly.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from contextlib import contextmanager


@contextmanager
def handle_stop_signals(handler: Callable[[int, object], None]):
    """Send SIGTERM, and SIGINT unless the process was started ignoring it (a background job), to
    ``handler(signum, frame)`` while the block runs; the previous handlers come back afterwards. Only
    the main thread can take signals: elsewhere nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    wanted = [signal.SIGTERM]
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        wanted.append(signal.SIGINT)
    before = {signum: signal.signal(signum, handler) for signum in wanted}
    try:
        yield
    finally:
        for signum, previous in before.items():
            signal.signal(signum, previous)


def signal_name(signum: int) -> str:
    """'SIGTERM' for 15: the message of the KeyboardInterrupt a stopped loop raises."""
    return signal.Signals(signum).name
