# The method probe (docs/probes.md), batch 16: H9 (anp.validation_gate) on top of H8 at casrl-v4's seeds and
# budget, read against casrl-v4's H8 jobs (examples/casrl-v4-cartpole.yaml); this file is the gate's arm, with
# its own oracle jobs. The gate is in anp, outside the pre-training key, so in a store that ran casrl-v4 this arm
# starts each seed from the cached pre-training.
name: probe-b16-cartpole-h8-validation-gate
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true, planner.prior_constraint_until: 20, ensemble.holdout_split: fixed,
                anp.validation_gate: true}   # H9 on top of v4's CASRL (H1 + H8 + H7)
  - name: oracle
seeds: [40, 41, 42, 43, 44]   # casrl-v4's
preset: study
overrides:
  adapt_episodes: 100
grid: {size: {l: 3, p_m: 3, c_m: 3}, episodes_per_cell: 1, lockstep: true}
resources: {device: cpu, threads: 1}
priority: normal   # behind casrl-v4's queued jobs, ahead of batch 15 (low)
