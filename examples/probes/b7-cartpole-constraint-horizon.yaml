# The method probe (docs/probes.md), batch 7: H4, H1 with the state constraints judged over the first 10 steps of
# the 20-step horizon only (planner.constraint_horizon: 10), against the oracle at batch 7's seeds (13-17).
name: probe-b7-cartpole-constraint-horizon
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true, planner.constraint_horizon: 10}   # H4 on top of H1
  - name: oracle
seeds: [13, 14, 15, 16, 17]
preset: study
overrides:
  adapt_episodes: 6
grid: {size: {l: 1, p_m: 3, c_m: 1}, episodes_per_cell: 1}
resources: {device: cpu, threads: 1}
priority: normal
