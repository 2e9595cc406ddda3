# The method probe (docs/probes.md), batch 6: H3 (H1 without the prior constraint) at five fresh seeds (8-12), to
# confirm or refute batch 5's unconfirmed +0.237. 6 adaptive episodes, the 3 cells at l = c_m = 0.6, p_m in {0.2, 0.6, 1.0}.
# Pre-training is cached per seed (CASRL_PRETRAIN_CACHE), so these jobs start at their first adaptive episode.
name: probe-b6-cartpole-replay-pretrain-no-prior
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true, planner.prior_constraint: false}   # H1 plus hypothesis H3: no prior constraint
  - name: oracle
seeds: [8, 9, 10, 11, 12]   # batch 6: paired with the H1 arm at the same seeds
preset: study
overrides:
  adapt_episodes: 6
grid: {size: {l: 1, p_m: 3, c_m: 1}, episodes_per_cell: 1}   # l = c_m = 0.6, p_m in {0.2, 0.6, 1.0}
resources: {device: cpu, threads: 1}
priority: normal
