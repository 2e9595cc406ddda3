name: planner-learning-reference
env: cartpole
methods:
- name: casrl
  overrides: {}
seeds: 2
episodes: null
preset: paper
overrides:
  adapt_episodes: 8
  pretrain.random_episodes: 5
  pretrain.mpc_episodes: 2
  pretrain.constrained_mpc_episodes: 2
  ensemble.epochs: 200
  ensemble.max_grad_steps: 20000
  ensemble.patience: 10
  anp.max_context: null
  anp.min_total_updates: 3000
  eval.mode: sample
  eval.sample_episodes: 4
grid: null
resources:
  device: cpu
  threads: 1
  queue: null
  timeout_s: null
priority: normal
