"""Stand-in runners for failure paths the real library reaches only by accident.

Workers load one through ``CASRL_RUNNER=svc_runners:<name>``; each honours the same
contract as ``casrl.run`` (sink, checkpoint store, should_stop, on_episode).
"""

from __future__ import annotations

from typing import Any


def nan_run(run_spec: Any, sink: Any, store: Any, resume: bool = True, should_stop: Any = None, on_episode: Any = None) -> dict:
    """Writes one episode, then hits a non-finite loss, as the library reports it."""
    record = {"phase": "pretrain", "episode": 0, "cell": None, "params": {}, "metrics": {"return": 1.0}}
    sink.write([record])
    store.save(1, b"state")
    if on_episode is not None:
        on_episode(record, 1, 3)
    raise FloatingPointError("non-finite loss in the dynamics model")
