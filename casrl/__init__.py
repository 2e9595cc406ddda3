"""Context-Aware Safe RL (Chen et al., ICRA 2021) as a library.

The one entry point for callers (the CLI, the workers):
``run(RunSpec(...), sink, checkpoint_store, resume=True)``.
"""

from casrl.registry import available_envs, available_methods
from casrl.run import RunStopped, resolve_config, run
from casrl.spec import RunSpec

__all__ = ["RunSpec", "RunStopped", "available_envs", "available_methods", "resolve_config", "run"]
__version__ = "0.1.0"
