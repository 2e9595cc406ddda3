"""What a job's run will produce, from the library's own schedule.

``casrl.run.build_schedule`` decides every episode of a run up front from the resolved
configuration and the seed.  The worker reads it (never changes it) to know which
(phase, episode, cell) rows a complete run stores: a job is finished only when all of
them are in the database, and a checkpoint is resumed from only when the rows before it
are.
"""

from __future__ import annotations

from typing import Any

from service.core.records import EpisodeKey


def planned_episodes(run_spec: Any, config: dict[str, Any] | None = None) -> list[EpisodeKey]:
    """The run's episodes in schedule order, as stored keys (cell '' when none).

    ``config`` is the resolved configuration the job row stores; an older row without
    one has its RunSpec resolved here.
    """
    from casrl.config import Config
    from casrl.registry import method_class
    from casrl.run import build_schedule, resolve_config

    cfg = Config.model_validate(config) if config is not None else resolve_config(run_spec)
    schedule = build_schedule(cfg, run_spec.env, run_spec.seed, method_class(run_spec.method).pretrains)
    return [(p.phase, int(p.index), "" if p.cell is None else str(p.cell)) for p in schedule]
