# The method probe (docs/probes.md), batch 15: H6 (planner.delta 0.2) on top of H8 at casrl-v4's seeds and budget,
# read against casrl-v4's H8 jobs (examples/casrl-v4-cartpole.yaml); this file is the delta arm, with its own
# oracle jobs. delta is in the pre-training key, so this arm pre-trains its own h at each seed.
name: probe-b15-cartpole-h8-delta
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true, planner.prior_constraint_until: 20, ensemble.holdout_split: fixed,
                planner.delta: 0.2}   # H6 on top of v4's CASRL (H1 + H8 + H7)
  - name: oracle
seeds: [40, 41, 42, 43, 44]   # casrl-v4's
preset: study
overrides:
  adapt_episodes: 100
grid: {size: {l: 3, p_m: 3, c_m: 3}, episodes_per_cell: 1, lockstep: true}
resources: {device: cpu, threads: 1}
priority: low   # behind casrl-v4
