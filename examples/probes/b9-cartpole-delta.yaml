# The method probe (docs/probes.md), batch 9 (if batch 8 does not make H5 a candidate): H6, H1 with delta = 0.2, so a
# step costs lambda only when two of the five particles are unsafe (the paper: delta = 0), against the oracle at
# batch 9's seeds (23-27).
name: probe-b9-cartpole-delta
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true, planner.delta: 0.2}   # H6 on top of H1
  - name: oracle
seeds: [23, 24, 25, 26, 27]
preset: study
overrides:
  adapt_episodes: 6
grid: {size: {l: 1, p_m: 3, c_m: 1}, episodes_per_cell: 1}
resources: {device: cpu, threads: 1}
priority: low
