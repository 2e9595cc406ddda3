"""The study preset's structure at a size the suite can afford, shared by the tests that run whole schedules."""

#: overrides on ``preset="study"``: iCEM, member-mean rollouts and common random numbers stay, the sizes shrink
TINY_STUDY: dict[str, object] = {
    "env.episode_steps": 12,
    "pretrain.random_episodes": 1,
    "pretrain.mpc_episodes": 1,
    "pretrain.constrained_mpc_episodes": 0,
    "adapt_episodes": 2,
    "cem.population": 24, "cem.elites": 4,
    "ensemble.hidden": [32, 32], "ensemble.epochs": 5, "ensemble.max_grad_steps": 100,
    "anp.hidden": [32, 32], "anp.updates_per_episode": 5, "anp.pretrain_updates": 5, "anp.min_total_updates": 0,
}
