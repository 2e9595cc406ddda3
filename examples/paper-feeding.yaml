# The paper's feeding study (issue: the five claims, reproduced through the service).
# CASRL, CASRL without the prior safety constraint, and PETS, 3 seeds each, the same
# 20 adaptive episodes and the same planner for all.
#   casrl up --workers 2 --submit examples/paper-feeding.yaml      (or: casrl submit ... --wait)
# Submitting it again runs only what is missing (docs/service.md, "Resubmission").
# Budget: 3 methods x 3 seeds = 9 jobs; per job the preset's pre-training + 20 adaptive
# + 15 evaluation episodes. A feeding control step costs seconds at the reference planner
# (docs/results.md): measure one job's wall time before sizing the run.
# Evaluation grid: the forward head speed a_f at 5 values over its whole T_adapt range
# [-1, 1] deg/s, crossed with a_theta at 3 (claim C3: violations at high a_f vs low a_f).
name: paper-feeding
env: feeding
methods:
  - name: casrl
  - name: casrl-no-prior
  - name: pets
seeds: 3
# the study preset: the paper's settings plus the deviations in docs/deviations.md (iCEM planner), the same for every method
preset: study
overrides:
  adapt_episodes: 20
grid: {size: {a_f: 5, a_theta: 3}, episodes_per_cell: 1}
resources: {device: cpu, threads: 1}
priority: normal
