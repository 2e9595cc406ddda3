# The method probe (docs/probes.md): CASRL with refit-h against the oracle, seeds 3-7, 6 adaptive episodes,
# evaluation on the 3 cells at l = c_m = 0.6 with p_m in {0.2, 0.6, 1.0}. Pre-training is cached per seed
# (CASRL_PRETRAIN_CACHE), so every variant after the first at a seed starts at its first adaptive episode.
name: probe-b4-cartpole-refit-h
env: cartpole
methods:
  - name: casrl
    overrides: {ensemble.refit_in_adapt: true}   # hypothesis H2 (docs/probes.md): h keeps learning, g learns the current residual
  - name: oracle
seeds: [3, 4, 5, 6, 7]   # batch 4: batch 3's seeds, paired with its default arm
preset: study
overrides:
  adapt_episodes: 6
grid: {size: {l: 1, p_m: 3, c_m: 1}, episodes_per_cell: 1}   # l = c_m = 0.6, p_m in {0.2, 0.6, 1.0}
resources: {device: cpu, threads: 1}
priority: normal
