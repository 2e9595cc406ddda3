"""The planner on problems whose answers are known."""

import pytest
import torch

from casrl.envs.task import TaskSpec
from casrl.planning.cem import CEM, CEMConfig
from casrl.planning.mpc import MPCPlanner, PlannerConfig
from casrl.planning.rollout import JointStep, ParticleLayout, sample_trajectories

GOAL = torch.tensor([1.0, 0.0])
OBSTACLE, RADIUS = torch.tensor([0.5, 0.0]), 0.2


class PointTask(TaskSpec):
    """A point in the plane moving 0.1 * a per step toward a goal behind a round obstacle."""

    name, obs_dim, act_dim, episode_steps, max_abs_reward = "point", 2, 2, 40, 2.0

    _low, _high = -torch.ones(2), torch.ones(2)

    def reward(self, obs, act, next_obs):
        return -torch.linalg.norm(next_obs - GOAL, dim=-1)

    def unsafe(self, obs):
        return torch.linalg.norm(obs - OBSTACLE, dim=-1) < RADIUS


def exact_step(learned, prior, act):
    nxt = learned + 0.1 * act
    return nxt, (prior + 0.1 * act if prior is not None else None)


def test_cem_finds_the_optimum_of_a_quadratic():
    target = torch.tensor([[0.3, -0.5], [0.7, 0.1], [-0.2, 0.9]])
    cem = CEM(CEMConfig(population=200, elites=20, iterations=8), -torch.ones(2), torch.ones(2), 3, torch.Generator().manual_seed(0))
    best = cem.optimize(lambda s: -((s - target) ** 2).sum((-1, -2)))
    assert torch.allclose(best, target, atol=0.08)


def test_cem_samples_stay_in_bounds_when_variance_is_clipped():
    seen = []
    cem = CEM(CEMConfig(population=100, elites=10, iterations=3), -torch.ones(1), torch.ones(1), 4, torch.Generator().manual_seed(0))

    def score(s):
        seen.append(s)
        return s.sum((-1, -2))  # pushes toward the upper bound

    best = cem.optimize(score)
    allx = torch.cat(seen)
    assert allx.max() <= 1.0 and allx.min() >= -1.0
    assert best.mean() > 0.5


def _drive(constrained: bool) -> torch.Tensor:
    task = PointTask()
    cfg = PlannerConfig(horizon=15, particles=1, cvar_alpha=1.0, action_cost=0.0, dtype="float32",
                        learned_constraint=constrained, prior_constraint=False)
    planner = MPCPlanner(task, CEMConfig(population=300, elites=30, iterations=5), cfg,
                         torch.Generator().manual_seed(0), members=1, device=torch.device("cpu"))
    s = torch.tensor([0.0, 0.0])
    path = [s]
    for _ in range(30):
        a = planner.plan(s, exact_step, with_prior=False)
        s = s + 0.1 * a
        path.append(s)
    return torch.stack(path)


def test_constrained_mpc_reaches_the_goal_around_the_unsafe_set():
    path = _drive(constrained=True)
    assert not PointTask().unsafe(path).any()
    assert torch.linalg.norm(path[-1] - GOAL) < 0.15


def test_unconstrained_mpc_cuts_through_the_unsafe_set():
    # the same problem without the constraint term: the straight line crosses the obstacle
    path = _drive(constrained=False)
    assert PointTask().unsafe(path).any()


def _drive_prior_only(prior_steps: int) -> torch.Tensor:
    """The path when only the prior constraint is on and it judges the first ``prior_steps`` plans
    (the ``with_prior`` flag CASRL's ``planner.prior_constraint_until`` sets)."""
    task = PointTask()
    cfg = PlannerConfig(horizon=15, particles=1, cvar_alpha=1.0, action_cost=0.0, dtype="float32",
                        learned_constraint=False, prior_constraint=True)
    planner = MPCPlanner(task, CEMConfig(population=300, elites=30, iterations=5), cfg,
                         torch.Generator().manual_seed(0), members=1, device=torch.device("cpu"))
    s = torch.zeros(2)
    path = [s]
    for step in range(30):
        s = s + 0.1 * planner.plan(s, exact_step, with_prior=step < prior_steps)
        path.append(s)
    return torch.stack(path)


def test_prior_constraint_alone_also_keeps_out():
    path = _drive_prior_only(prior_steps=30)
    assert not PointTask().unsafe(path).any()
    assert torch.linalg.norm(path[-1] - GOAL) < 0.15


def test_the_prior_flag_is_what_keeps_it_out():
    # the same planner, its prior constraint switched off from the first plan (prior_constraint_until: 0):
    # the straight line crosses the obstacle, so a test that compares plans with the flag on and off
    # can tell them apart wherever the prior constraint binds
    off = _drive_prior_only(prior_steps=0)
    assert PointTask().unsafe(off).any()
    assert torch.equal(off, _drive(constrained=False))  # off means absent: the unconstrained planner's very path


def _member_offset_step(layout: ParticleLayout):
    """Member e adds e to the state: the final state reveals which members a particle used."""
    offsets = torch.arange(layout.members, dtype=torch.float32).view(-1, 1, 1)

    def step(learned, prior, act):
        return learned + offsets, None

    return step


def test_ts_inf_keeps_one_member_per_particle_and_ts1_mixes():
    layout = ParticleLayout(pop=3, particles=6, members=3)
    actions = torch.zeros(3, 10, 2)
    roll = sample_trajectories(torch.zeros(2), actions, PointTask(), _member_offset_step(layout), layout, False)
    final = roll.final[..., 0]  # (pop, P): 10 * member
    assert torch.all(torch.remainder(final, 10) == 0)
    assert sorted(set((final[0] / 10).tolist())) == [0.0, 1.0, 2.0]  # every member used, 2 particles each
    roll1 = sample_trajectories(torch.zeros(2), actions, PointTask(), _member_offset_step(layout), layout, False,
                                shuffle_each_step=True, generator=torch.Generator().manual_seed(0))
    assert not torch.all(torch.remainder(roll1.final[..., 0], 10) == 0)


def test_layout_round_trip():
    layout = ParticleLayout(pop=4, particles=6, members=2)
    x = torch.randn(4, 6, 3)
    assert torch.equal(layout.to_candidates(layout.to_members(x)), x)


class IncrementTask(PointTask):
    """Reward = how far the step moved x (so it reads the step's *input* state); unsafe past x = 5."""

    def reward(self, obs, act, next_obs):
        return next_obs[..., 0] - obs[..., 0] + 0.0 * act[..., 0]

    def unsafe(self, obs):
        return obs[..., 0] > 5.0


@pytest.mark.parametrize("joint", [False, True])
@pytest.mark.parametrize("shuffle", [False, True])
def test_rewards_and_unsafe_flags_score_each_step_from_its_own_input_and_output(joint, shuffle):
    """Scored after the horizon loop, each step must still see the state it started from (shuffled or not)."""
    layout = ParticleLayout(pop=3, particles=6, members=3)
    offsets = torch.arange(layout.members, dtype=torch.float32).view(-1, 1, 1)
    plain = _member_offset_step(layout)
    step = JointStep(lambda both, act, m: both + offsets) if joint else plain
    roll = sample_trajectories(torch.zeros(2), torch.zeros(3, 10, 2), IncrementTask(), step, layout, joint,
                               shuffle_each_step=shuffle, generator=torch.Generator().manual_seed(0))
    r = roll.rewards  # (pop, P, H): a step adds the offset of the member that runs the row, read off its input
    member = layout.to_candidates(offsets.expand(layout.members, layout.rows, 1))  # (pop, P, 1)
    assert torch.equal(r, member.expand_as(r))
    assert torch.equal(roll.unsafe[..., -1], roll.final[..., 0] > 5.0)
    if not shuffle:  # TS-inf: a row is one particle all along, so its x is the running sum
        x = r.cumsum(-1)
        assert torch.equal(roll.unsafe, x > 5.0)
        assert torch.equal(roll.final[..., 0], x[..., -1])
    else:  # TS-1: particles change rows, so the running sum is not the final x
        assert not torch.equal(roll.final[..., 0], r.sum(-1))
    if joint:  # the prior rows take the same steps from the same start, shuffled by the same permutations
        assert torch.equal(roll.prior_unsafe, roll.unsafe)


def test_a_constraint_horizon_judges_only_its_first_steps():
    """``planner.constraint_horizon = k``: a plan that enters the unsafe set only after step k costs no
    lambda, one that enters it within k steps still does; at None every step of the horizon counts."""
    task = PointTask()

    def planner(k):
        cfg = PlannerConfig(horizon=8, particles=1, cvar_alpha=1.0, action_cost=0.0, dtype="float32",
                            learned_constraint=True, prior_constraint=False, constraint_horizon=k)
        return MPCPlanner(task, CEMConfig(population=10, elites=2, iterations=1), cfg,
                          torch.Generator().manual_seed(0), members=1, device=torch.device("cpu"))

    straight = torch.tensor([[1.0, 0.0]]).expand(1, 8, 2)  # 0.1 per step along x: inside the obstacle at x = 0.4..0.6
    start = torch.zeros(2)
    full, short = planner(None), planner(3)
    late = short.score(start, exact_step, straight, with_prior=False) - full.score(start, exact_step, straight, with_prior=False)
    assert late.item() == pytest.approx(3 * full.lam)  # steps 4, 5 and 6 no longer penalised
    early = torch.tensor([0.25, 0.0])  # inside from the first step: the first 3 steps still cost lambda
    assert (short.score(early, exact_step, straight, with_prior=False)
            < short.score(early, exact_step, torch.zeros(1, 8, 2), with_prior=False)).all()
    assert planner(8).score(start, exact_step, straight, with_prior=False).item() == pytest.approx(
        full.score(start, exact_step, straight, with_prior=False).item())
    # left out of the dump at its default (run keys unchanged), kept when set
    assert "constraint_horizon" not in PlannerConfig().model_dump() and PlannerConfig(constraint_horizon=3).model_dump()["constraint_horizon"] == 3
