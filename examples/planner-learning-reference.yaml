# The reference-planner arm of the planner comparison: see planner-learning-study.yaml.
# The paper preset's planner (CEM, 500 x 20 sampled particles, 5 iterations, best sample) with
# every non-planner deviation of the study preset (casrl.config.STUDY_DEVIATIONS) restated here,
# so that the two arms differ only in the planner.
name: planner-learning-reference
env: cartpole
methods:
  - name: casrl
seeds: 2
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
resources: {device: cpu, threads: 1}
priority: normal
