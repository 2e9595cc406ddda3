# What the study planner does to learning, next to the reference planner (issue: planning cost).
# Two experiments that differ only in the planner: this one (the study preset's iCEM, 80 -> 51
# candidates x 5 member-mean particles) and planner-learning-reference.yaml (the paper's CEM,
# 500 candidates x 20 sampled particles x 5 iterations). Everything else is the study preset.
# The schedule is shortened so that the reference arm fits on a CPU (about 1.4 s per control
# step with bf16 on an AMX host, 2.6 s in fp32): 5 random + 2 MPC + 2 constrained-MPC
# pre-training episodes, 8 adaptive episodes, 4 evaluation episodes sampled from T_adapt.
# The same seeds draw the same disturbance sequences in both arms.
name: planner-learning-study
env: cartpole
methods:
  - name: casrl
seeds: 2
preset: study
overrides:
  adapt_episodes: 8
  pretrain.mpc_episodes: 2
  pretrain.constrained_mpc_episodes: 2
  eval.mode: sample
  eval.sample_episodes: 4
resources: {device: cpu, threads: 1}
priority: normal
