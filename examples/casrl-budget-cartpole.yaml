# The budget curve (docs/probes.md, "The budget curve"): CASRL as the casrl-v2 study runs it, PETS and the
# oracle, at 100 adaptive episodes (the paper's budget) at seeds 0 and 1, the 27-cell grid in lockstep.
# A description, not a test: two seeds decide nothing. Episode i meets the same draw as episode i of the
# casrl-v2 study (the schedule is drawn per episode index), so its evaluation reads against v2's at 40.
#   casrl submit examples/casrl-budget-cartpole.yaml        (queued at low priority behind casrl-v2)
name: casrl-budget-cartpole
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true}   # as in casrl-v2
  - name: pets
  - name: oracle
seeds: [0, 1]
preset: study
overrides:
  adapt_episodes: 100
grid: {size: {l: 3, p_m: 3, c_m: 3}, episodes_per_cell: 1, lockstep: true}
resources: {device: cpu, threads: 1}
priority: low
