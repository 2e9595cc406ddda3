# The method probe (docs/probes.md): CASRL with H1 and without the prior constraint, against the oracle, seeds 3-7, 6 adaptive episodes,
# evaluation on the 3 cells at l = c_m = 0.6 with p_m in {0.2, 0.6, 1.0}. Pre-training is cached per seed
# (CASRL_PRETRAIN_CACHE), so every variant after the first at a seed starts at its first adaptive episode.
name: probe-b5-cartpole-replay-pretrain-no-prior
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true, planner.prior_constraint: false}   # H1 (adopted) plus hypothesis H3: no prior constraint
  - name: oracle
seeds: [3, 4, 5, 6, 7]   # batch 5: batch 3's seeds, paired with its H1 arm
preset: study
overrides:
  adapt_episodes: 6
grid: {size: {l: 1, p_m: 3, c_m: 1}, episodes_per_cell: 1}   # l = c_m = 0.6, p_m in {0.2, 0.6, 1.0}
resources: {device: cpu, threads: 1}
priority: normal
