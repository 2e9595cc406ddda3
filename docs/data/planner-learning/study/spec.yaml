name: planner-learning-study
env: cartpole
methods:
- name: casrl
  overrides: {}
seeds: 2
episodes: null
preset: study
overrides:
  adapt_episodes: 8
  pretrain.mpc_episodes: 2
  pretrain.constrained_mpc_episodes: 2
  eval.mode: sample
  eval.sample_episodes: 4
grid: null
resources:
  device: cpu
  threads: 1
  queue: null
  timeout_s: null
priority: normal
