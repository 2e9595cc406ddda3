"""SIGTERM inside the work-horse: ask the running job to stop at its next control step.

Installed by the worker as soon as the horse is forked (before the job function is even
imported), so a preemption that arrives early is remembered instead of killing the horse.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType

#: set by SIGTERM; the job turns it into "checkpointed, requeued"
preempted = threading.Event()


def on_sigterm(signum: int, frame: FrameType | None) -> None:
    preempted.set()


def install_horse_handlers() -> None:
    preempted.clear()
    signal.signal(signal.SIGTERM, on_sigterm)
