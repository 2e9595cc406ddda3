# The method probe (docs/probes.md), batch 6: CASRL with H1 (the candidate default) against the oracle, five fresh
# seeds (8-12), 6 adaptive episodes, evaluation on the 3 cells at l = c_m = 0.6 with p_m in {0.2, 0.6, 1.0}.
# Pre-training is cached per seed (CASRL_PRETRAIN_CACHE): the first job at a seed pre-trains, every later one reuses it.
name: probe-b6-cartpole-replay-pretrain
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true}   # H1, adopted in batch 3: the base of batch 6
  - name: oracle
seeds: [8, 9, 10, 11, 12]   # batch 6: five fresh seeds, none of batches 1-5
preset: study
overrides:
  adapt_episodes: 6
grid: {size: {l: 1, p_m: 3, c_m: 1}, episodes_per_cell: 1}   # l = c_m = 0.6, p_m in {0.2, 0.6, 1.0}
resources: {device: cpu, threads: 1}
priority: normal
