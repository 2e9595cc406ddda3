# CASRL v3 on the cart-pole: the paper's 100 adaptive episodes at five seeds, the study the budget curve's
# rule calls for (docs/probes.md, "The casrl-v3 study"; the rule was written before any of its jobs ran).
# CASRL runs with the overrides the probes have adopted when its jobs are submitted (so far H1,
# anp.replay_pretrain); they are written here first and never changed while its jobs run.
# Seeds 0 and 1 are the budget curve's configuration: on the host kind that ran it (AVX-512) they repeat
# docs/data/casrl-budget/ bit for bit, which is a free check. PETS and the oracle do not depend on any probe,
# so they can be queued first.
#   casrl up --workers 2 --submit examples/casrl-v3-cartpole.yaml
# Cost, from the budget curve (start to finish beside a second worker, AVX-512 host): CASRL 25-35 min and PETS
# 9-12 min a job; on an AVX2-only host roughly four times that.
name: casrl-v3-cartpole
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true}   # H1, adopted in batch 3 of the probes
  - name: pets
  - name: oracle
seeds: [2, 3, 4, 0, 1]   # seeds 0-4; 2-4 first, since 0 and 1 repeat the budget curve (jobs run seed by seed)
preset: study
overrides:
  adapt_episodes: 100
grid: {size: {l: 3, p_m: 3, c_m: 3}, episodes_per_cell: 1, lockstep: true}
resources: {device: cpu, threads: 1}
priority: normal
