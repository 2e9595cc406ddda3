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


def trained(spec, stop=None, before=None):  # noqa: ANN001, ANN201
    """``spec``'s method, its config, schedule and environment, after the schedule's training episodes.

    Plays every episode before the first evaluation one (or up to and including the first where
    ``stop(plan)`` holds), ending each phase as ``casrl.run`` does; ``before(method, plan)`` runs ahead
    of each episode. The tests that need a trained method without a whole ``run`` share this loop.
    """
    import torch

    from casrl.registry import make_env, make_task, method_class
    from casrl.run import build_schedule, resolve_config, run_episode

    cfg = resolve_config(spec)
    cls = method_class(spec.method)
    method = cls(cfg, make_task(spec.env, cfg.env.episode_steps), torch.device("cpu"), spec.seed)
    schedule = build_schedule(cfg, spec.env, spec.seed, cls.pretrains)
    env = make_env(spec.env, cfg.env.episode_steps)
    for k, plan in enumerate(schedule):
        if plan.phase == "eval":
            break
        if before is not None:
            before(method, plan)
        run_episode(env, method, plan, None)
        if schedule[k + 1].phase != plan.phase:
            method.end_phase(plan.phase)
        if stop is not None and stop(plan):
            break
    return method, cfg, schedule, env
