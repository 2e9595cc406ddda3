"""A thread that keeps announcing something in Redis until it is halted.

Workers announce themselves (``<namespace>:worker:<name>``, expiring after
``PRESENCE_TTL_S``) and every process of a deployment announces the deployment
(``casrl:deployment:<namespace>``).  Expiring keys, not registries, so a SIGKILLed
process stops being counted on its own, and a Redis restart is healed by the next beat.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from redis.exceptions import RedisError

from service.core.queue import PRESENCE_TTL_S

log = logging.getLogger(__name__)


class Beacon(threading.Thread):
    """Calls ``beat()`` now and every ``interval_s``; ``on_halt()`` once when halted."""

    def __init__(
        self, beat: Callable[[], None], on_halt: Callable[[], None] | None = None, interval_s: float = PRESENCE_TTL_S / 3
    ) -> None:
        super().__init__(name="casrl-beacon", daemon=True)
        self.beat = beat
        self.on_halt = on_halt
        self.interval_s = interval_s
        self._halt = threading.Event()

    def start(self) -> None:
        self._try()
        super().start()

    def _try(self) -> None:
        try:
            self.beat()
        except RedisError as exc:
            log.warning("presence: Redis unreachable (%s); retrying", type(exc).__name__)

    def run(self) -> None:
        while not self._halt.wait(self.interval_s):
            self._try()

    def halt(self) -> None:
        self._halt.set()
        if self.on_halt is not None:
            try:
                self.on_halt()
            except RedisError:
                pass
