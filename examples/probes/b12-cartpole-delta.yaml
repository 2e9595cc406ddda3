# The method probe (docs/probes.md), batch 12: H6 (planner.delta 0.2 on top of H1) against H1 at fresh seeds 28-32,
# with PETS beside them, 3 evaluation episodes per cell; this file is the delta arm, with its own oracle jobs.
name: probe-b12-cartpole-delta
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true, planner.delta: 0.2}   # H6 on top of H1
  - name: oracle
seeds: [28, 29, 30, 31, 32]   # batch 12
preset: study
overrides:
  adapt_episodes: 6
grid: {size: {l: 1, p_m: 3, c_m: 1}, episodes_per_cell: 3}   # l = c_m = 0.6, p_m in {0.2, 0.6, 1.0}, 3 episodes each
resources: {device: cpu, threads: 1}
priority: normal
