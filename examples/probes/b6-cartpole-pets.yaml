# The method probe (docs/probes.md), batch 6: PETS against the oracle at batch 6's seeds (8-12), 6 adaptive episodes,
# the 3 cells at l = c_m = 0.6 with p_m in {0.2, 0.6, 1.0}; the secondary comparison (does CASRL beat PETS).
name: probe-b6-cartpole-pets
env: cartpole
methods:
  - name: pets
  - name: oracle
seeds: [8, 9, 10, 11, 12]   # batch 6
preset: study
overrides:
  adapt_episodes: 6
grid: {size: {l: 1, p_m: 3, c_m: 1}, episodes_per_cell: 1}   # l = c_m = 0.6, p_m in {0.2, 0.6, 1.0}
resources: {device: cpu, threads: 1}
priority: normal
