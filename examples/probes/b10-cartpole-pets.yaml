# The method probe (docs/probes.md), batch 10: PETS against the oracle at the seeds of batches 7-9 (13-27), where H1
# ran without a PETS arm beside it; 6 adaptive episodes, the 3 cells at l = c_m = 0.6 with p_m in {0.2, 0.6, 1.0}.
# The question: at the probe budget, is CASRL with H1 above PETS, level, or below (the secondary of batches 3 and 6,
# at 15 seeds none of those comparisons saw)?
name: probe-b10-cartpole-pets
env: cartpole
methods:
  - name: pets
  - name: oracle
seeds: [13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27]   # batches 7, 8 and 9
preset: study
overrides:
  adapt_episodes: 6
grid: {size: {l: 1, p_m: 3, c_m: 1}, episodes_per_cell: 1}   # l = c_m = 0.6, p_m in {0.2, 0.6, 1.0}
resources: {device: cpu, threads: 1}
priority: low
