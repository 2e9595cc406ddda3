# The method probe (docs/probes.md), batch 13: h's holdout drawn afresh at each fit (the recorded behaviour) against
# a fixed holdout (H7), both for CASRL (with H1) and PETS, at fresh seeds 33-37; this file is the redrawn arm.
name: probe-b13-cartpole-redrawn
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true}   # H1, the current candidate default
  - name: pets
  - name: oracle
seeds: [33, 34, 35, 36, 37]   # batch 13
preset: study
overrides:
  adapt_episodes: 6
grid: {size: {l: 1, p_m: 3, c_m: 1}, episodes_per_cell: 3}   # l = c_m = 0.6, p_m in {0.2, 0.6, 1.0}, 3 episodes each
resources: {device: cpu, threads: 1}
priority: normal
