"""``anp.replay_pretrain_pinned``: T_pre stays in g's replay however long adaptation runs."""

import pytest
import torch
from pydantic import ValidationError

from casrl import RunSpec
from casrl.buffer import Episode, EpisodicReplay
from casrl.run import resolve_config
from tiny_study import TINY_STUDY, trained


def _episode(i: float) -> Episode:
    return Episode(torch.full((2, 1), i), torch.zeros(2, 1), torch.zeros(2, 1), torch.zeros(2, dtype=torch.bool))


def test_pinned_episodes_sit_outside_the_cap_and_survive_a_checkpoint() -> None:
    r = EpisodicReplay(capacity=3)
    for i in range(2):
        r.add(_episode(float(i)))
    r.pin()
    for i in range(2, 8):
        r.add(_episode(float(i)))
    assert [float(e.obs[0, 0]) for e in r.episodes] == [0.0, 1.0, 5.0, 6.0, 7.0]
    back = EpisodicReplay()
    back.load_state_dict(r.state_dict())
    back.add(_episode(8.0))
    assert [float(e.obs[0, 0]) for e in back.episodes] == [0.0, 1.0, 6.0, 7.0, 8.0]
    assert "pinned" not in EpisodicReplay(3).state_dict()  # a checkpoint without pinning reads as before


def _replay_after_adaptation(**extra: object) -> tuple[list[Episode], list[Episode]]:
    overrides = {**TINY_STUDY, "adapt_episodes": 3, "anp.replay_episodes": 2, "anp.replay_pretrain": True, **extra}
    spec = RunSpec(env="cartpole", method="casrl", seed=3, preset="study", overrides=overrides, threads=1)
    method, _, _, _ = trained(spec)
    return method.replay.episodes, method.pretrain_data.episodes


def test_t_pre_outlives_the_cap_only_when_pinned() -> None:
    kept, pre = _replay_after_adaptation(**{"anp.replay_pretrain_pinned": True})
    assert len(pre) == 2 and len(kept) == len(pre) + 2  # T_pre, then the last 2 of 3 adaptive episodes
    assert all(torch.equal(a.obs, b.obs) for a, b in zip(kept[: len(pre)], pre))
    evicted, pre = _replay_after_adaptation()
    assert len(evicted) == 2 and not any(torch.equal(e.obs, p.obs) for e in evicted for p in pre)


def test_pinning_without_t_pre_in_the_replay_is_refused() -> None:
    spec = RunSpec(env="cartpole", method="casrl", seed=0, preset="study", overrides={"anp.replay_pretrain_pinned": True})
    with pytest.raises((ValidationError, ValueError), match="replay_pretrain"):
        resolve_config(spec)
