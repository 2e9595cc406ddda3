# The method probe (docs/probes.md), batch 9: CASRL with H1 (the candidate default), the base of batch 9, against
# the oracle at five fresh seeds (23-27), 6 adaptive episodes, the 3 cells at l = c_m = 0.6 with p_m in {0.2, 0.6, 1.0}.
name: probe-b9-cartpole-replay-pretrain
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true}   # H1
  - name: oracle
seeds: [23, 24, 25, 26, 27]   # batch 9: none of batches 1-8 used them
preset: study
overrides:
  adapt_episodes: 6
grid: {size: {l: 1, p_m: 3, c_m: 1}, episodes_per_cell: 1}   # l = c_m = 0.6, p_m in {0.2, 0.6, 1.0}
resources: {device: cpu, threads: 1}
priority: low   # behind batch 8
