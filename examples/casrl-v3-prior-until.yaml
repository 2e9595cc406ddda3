# Batch 14 of the method probes (docs/probes.md; the rule was written before any of its jobs ran):
# casrl-v3's CASRL with the prior constraint kept for the first 20 control steps of each episode only (H8),
# at v3's seeds, schedule, budget and grid. PETS has no prior constraint, so v3's PETS jobs serve as they are.
#   casrl up --workers 2 --submit examples/casrl-v3-prior-until.yaml
# Cost on an AVX-512 host beside a second worker: CASRL 35-50 min a job, the oracle about 3 min.
name: casrl-v3-prior-until
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true, planner.prior_constraint_until: 20}   # H1 (batch 3) and H8 (batch 14)
  - name: oracle
seeds: [2, 3, 4, 0, 1]
preset: study
overrides:
  adapt_episodes: 100
grid: {size: {l: 3, p_m: 3, c_m: 3}, episodes_per_cell: 1, lockstep: true}
resources: {device: cpu, threads: 1}
priority: normal
