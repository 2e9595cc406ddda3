"""Gymnasium registration of the library's environments (importing this registers them)."""

from gymnasium.envs.registration import register, registry

from casrl.registry import ENVS

for _entry in ENVS.values():
    if _entry.gym_id not in registry:
        register(id=_entry.gym_id, entry_point=_entry.env_class)
