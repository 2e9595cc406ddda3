# The base arm of the casrl-v4 confirmation (docs/probes.md, "The casrl-v4 study"): CASRL with H1 and the
# holdout correction H7, without H8, at v4's seeds, with its own oracle jobs (the same ceiling).
name: casrl-v4-h1
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true, ensemble.holdout_split: fixed}
  - name: oracle
seeds: [40, 41, 42, 43, 44]
preset: study
overrides:
  adapt_episodes: 100
grid: {size: {l: 3, p_m: 3, c_m: 3}, episodes_per_cell: 1, lockstep: true}
resources: {device: cpu, threads: 1}
priority: normal
