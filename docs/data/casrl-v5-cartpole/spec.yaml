name: casrl-v5-cartpole
env: cartpole
methods:
- name: casrl
  overrides:
    anp.replay_pretrain: true
    anp.updates_per_episode: 300
    ensemble.holdout_split: fixed
    planner.prior_constraint_until: 20
- name: pets
  overrides:
    ensemble.holdout_split: fixed
- name: oracle
  overrides: {}
seeds:
- 45
- 46
- 47
- 48
- 49
episodes: null
preset: study
overrides:
  adapt_episodes: 100
grid:
  mode: grid
  size:
    c_m: 3
    l: 3
    p_m: 3
  axes: null
  episodes_per_cell: 1
  sample_episodes: null
  lockstep: true
resources:
  device: cpu
  threads: 1
  queue: null
  timeout_s: null
priority: normal
