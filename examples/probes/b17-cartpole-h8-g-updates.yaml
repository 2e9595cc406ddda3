# The method probe (docs/probes.md), batch 17: H10 (anp.updates_per_episode: 300, three times g's updates) on top
# of H8 at casrl-v4's seeds and budget, read against casrl-v4's H8 jobs (examples/casrl-v4-cartpole.yaml); this
# file is H10's arm, with its own oracle jobs. The update count is in anp, outside the pre-training key, so in a
# store that holds the seeds' cached pre-training this arm starts each seed from it.
name: probe-b17-cartpole-h8-g-updates
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true, planner.prior_constraint_until: 20, ensemble.holdout_split: fixed,
                anp.updates_per_episode: 300}   # H10 on top of v4's CASRL (H1 + H8 + H7)
  - name: oracle
seeds: [40, 41, 42, 43, 44]   # casrl-v4's
preset: study
overrides:
  adapt_episodes: 100
grid: {size: {l: 3, p_m: 3, c_m: 3}, episodes_per_cell: 1, lockstep: true}
resources: {device: cpu, threads: 1}
priority: normal   # submitted after casrl-v4 and before batch 16 (same priority: first submitted, first run)
