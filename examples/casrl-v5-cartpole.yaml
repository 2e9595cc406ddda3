# CASRL v5 on the cart-pole: the confirmation of H10 (anp.updates_per_episode: 300, batch 17's candidate) at five
# fresh seeds, the paper's 100 adaptive episodes (docs/probes.md, "The casrl-v5 study"; the rule was written
# before any of its jobs ran). CASRL carries every adopted override: H1 (anp.replay_pretrain, batch 3), H8
# (planner.prior_constraint_until, confirmed by casrl-v4), the holdout correction H7 (ensemble.holdout_split:
# fixed, batch 13), which PETS carries too, and H10. Its H8 arm, the base of the confirmation, is
# examples/casrl-v5-h8.yaml (same seeds).
#   casrl up --workers 2 --submit examples/casrl-v5-cartpole.yaml --submit examples/casrl-v5-h8.yaml
# Cost on an AVX-512 host beside a second worker: CASRL about 50 min a job, PETS about 15, the oracle 3-5.
name: casrl-v5-cartpole
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true, planner.prior_constraint_until: 20, ensemble.holdout_split: fixed,
                anp.updates_per_episode: 300}
  - name: pets
    overrides: {ensemble.holdout_split: fixed}
  - name: oracle
seeds: [45, 46, 47, 48, 49]   # new to every study and batch
preset: study
overrides:
  adapt_episodes: 100
grid: {size: {l: 3, p_m: 3, c_m: 3}, episodes_per_cell: 1, lockstep: true}
resources: {device: cpu, threads: 1}
priority: normal
