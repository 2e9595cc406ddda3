# The method probe (docs/probes.md): CASRL replay-pretrain against the oracle, 3 seeds, 6 adaptive episodes,
# evaluation on the 4 cells at l = 0.6 with p_m, c_m in {0.2, 1.0}. Pre-training is cached per seed
# (CASRL_PRETRAIN_CACHE), so every variant after the first at a seed starts at its first adaptive episode.
name: probe-cartpole-replay-pretrain
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true}   # hypothesis H1 (docs/probes.md): g keeps the T_pre transitions in its replay
  - name: oracle
seeds: 3
preset: study
overrides:
  adapt_episodes: 6
grid: {size: {l: 1, p_m: 2, c_m: 2}, episodes_per_cell: 1}
resources: {device: cpu, threads: 1}
priority: normal
