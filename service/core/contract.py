"""A job's contract: a ``casrl.RunSpec``, the ``casrl.Config`` it resolves to, and its run key.

The job row stores the first two (``jobs.run_spec`` is ``RunSpec.model_dump()``,
``jobs.config`` the resolved configuration); the run key names what the job computes
(see ``service.experiments.resubmit``).
"""

from __future__ import annotations

import hashlib
import json
from functools import lru_cache
from typing import Any

from casrl.spec import RunSpec


@lru_cache(maxsize=512)
def _resolved_json(run_json: str) -> str:
    from casrl import resolve_config

    return json.dumps(resolve_config(RunSpec.model_validate_json(run_json)).model_dump(mode="json"), sort_keys=True)


def resolved_config(run: RunSpec | dict[str, Any]) -> dict[str, Any]:
    """The job's resolved ``casrl.Config`` as stored on its row (JSON-ready).

    It does not depend on the seed, device or threads, so seeds share one resolution.
    Raises ValueError for a RunSpec this library rejects.
    """
    spec = run if isinstance(run, RunSpec) else RunSpec.model_validate(run)
    key = spec.model_copy(update={"seed": 0, "device": "cpu", "threads": None}).model_dump_json()
    return json.loads(_resolved_json(key))


def run_key(run_spec: RunSpec | dict[str, Any]) -> str:
    """The job's identity: sha256 of its RunSpec (less device, threads) and resolved config."""
    run = run_spec if isinstance(run_spec, RunSpec) else RunSpec.model_validate(run_spec)
    spec = run.model_dump(exclude={"device", "threads"})
    text = json.dumps({"spec": spec, "config": resolved_config(run)}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


@lru_cache(maxsize=512)
def _planned_count(run_json: str) -> int:
    from casrl.config import Config
    from casrl.registry import method_class
    from casrl.run import build_schedule

    run = RunSpec.model_validate_json(run_json)
    cfg = Config.model_validate(resolved_config(run))
    return len(build_schedule(cfg, run.env, run.seed, method_class(run.method).pretrains))


def planned_episode_count(run: RunSpec) -> int:
    """How many episodes the library's schedule plans for the job (every phase).

    The schedule's length does not depend on the seed, so seeds share one count.
    """
    return _planned_count(run.model_copy(update={"seed": 0, "device": "cpu", "threads": None}).model_dump_json())
