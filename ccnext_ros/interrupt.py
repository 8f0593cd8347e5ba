"""SIGINT before a node has started: a quiet end instead of a KeyboardInterrupt traceback.

Importing a node takes a second or more (rclpy, the message packages, torch), and a SIGINT in that time
raised KeyboardInterrupt deep inside an import: a traceback for a user who only changed their mind.
`quiet_until_started` (called first by the console scripts in ccnext_ros.start and by `python -m` of
each node) makes SIGINT end the process at once; `started()` puts Python's default handler back before
rclpy.init, which chains to it: from then on Ctrl-C is the node's clean shutdown.
"""

from __future__ import annotations

import os
import signal
from typing import Any


def _exit_quietly(signum: int, frame: Any) -> None:
    os._exit(0)   # nothing is open yet: no node, no DDS participant, no file


def quiet_until_started() -> None:
    """SIGINT ends the process at once, with status 0 and nothing printed, until `started()`; a SIGINT
    the parent had ignored (a job started with `&`) stays ignored."""
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _exit_quietly)


def started() -> None:
    """SIGINT raises KeyboardInterrupt again (Python's default), which the node's shutdown expects."""
    if signal.getsignal(signal.SIGINT) is _exit_quietly:
        signal.signal(signal.SIGINT, signal.default_int_handler)
