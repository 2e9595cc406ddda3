# The base arm of the casrl-v5 confirmation (docs/probes.md, "The casrl-v5 study"): CASRL with H1 + H8 + H7,
# without H10 (g's 100 updates per episode), at v5's seeds, with its own oracle jobs (the same ceiling).
name: casrl-v5-h8
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true, planner.prior_constraint_until: 20, ensemble.holdout_split: fixed}
  - name: oracle
seeds: [45, 46, 47, 48, 49]
preset: study
overrides:
  adapt_episodes: 100
grid: {size: {l: 3, p_m: 3, c_m: 3}, episodes_per_cell: 1, lockstep: true}
resources: {device: cpu, threads: 1}
priority: normal
