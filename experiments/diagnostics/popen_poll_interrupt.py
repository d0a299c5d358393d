"""Why the local launcher's stop signals only set a flag (issue 17): a KeyboardInterrupt raised by a
signal handler just after ``Popen.poll`` takes its waitpid lock (CPython 3.11 acquires it outside the
try that releases it) leaves the lock held, and every later ``wait()`` on that Popen blocks forever.

This polls a child in a busy loop while a helper thread sends this process SIGTERM, whose handler
raises KeyboardInterrupt, and counts the tries that leave the lock held. Rare and load-dependent: on
the 2-core AMD EPYC, 5 of 4,000 tries with three training processes beside it, 0 of 4,000 and 0 of
8,000 on the quiet machine (fifteenth session).

    uv run python experiments/diagnostics/popen_poll_interrupt.py --tries 4000
"""

from __future__ import annotations

import argparse
import os
import queue
import random
import signal
import subprocess
import threading
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tries", type=int, default=4000)
    args = parser.parse_args()
    delays: queue.Queue = queue.Queue()

    def send_sigterm_after_each_delay() -> None:
        while True:
            time.sleep(delays.get())
            os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=send_sigterm_after_each_delay, daemon=True).start()

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupt)
    held = 0
    for _ in range(args.tries):
        child = subprocess.Popen(["sleep", "30"])
        delays.put(random.uniform(0.001, 0.02))
        try:
            while True:
                child.poll()
        except KeyboardInterrupt:
            held += child._waitpid_lock.locked()
        child.kill()
        if not child._waitpid_lock.locked():
            child.wait()
    print(f"waitpid lock left held after a KeyboardInterrupt in poll(): {held} of {args.tries} tries")


if __name__ == "__main__":
    main()
