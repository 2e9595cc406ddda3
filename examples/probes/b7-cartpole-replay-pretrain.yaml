# The method probe (docs/probes.md), batch 7: CASRL with H1 (the candidate default), the base of batch 7, against
# the oracle at five fresh seeds (13-17), 6 adaptive episodes, the 3 cells at l = c_m = 0.6 with p_m in {0.2, 0.6, 1.0}.
name: probe-b7-cartpole-replay-pretrain
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true}   # H1
  - name: oracle
seeds: [13, 14, 15, 16, 17]   # batch 7: none of batches 1-6 used them
preset: study
overrides:
  adapt_episodes: 6
grid: {size: {l: 1, p_m: 3, c_m: 1}, episodes_per_cell: 1}   # l = c_m = 0.6, p_m in {0.2, 0.6, 1.0}
resources: {device: cpu, threads: 1}
priority: normal
