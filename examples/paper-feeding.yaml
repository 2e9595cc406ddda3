# The paper's feeding study (issue: the five claims, reproduced through the service).
# CASRL, CASRL without the prior safety constraint, and PETS, 3 seeds each, the same
# 20 adaptive episodes and the same planner for all.
#   casrl up --workers 2 --submit examples/paper-feeding.yaml      (or: casrl submit ... --wait)
# Submitting it again runs only what is missing (docs/service.md, "Resubmission").
# Budget: 3 methods x 3 seeds = 9 jobs; per job 15 pre-training + 20 adaptive + 10 evaluation
# episodes of 200 steps. Measured: a CASRL control step at the study preset costs 237 ms on a
# 2-core AVX-512 host without AMX (about 50 s of planning per episode), so a job takes about
# 35-40 minutes of one core and the 9 jobs about 3 hours on 2 workers.
# Evaluation grid: the forward head speed a_f at 5 values over its whole T_adapt range
# [-1, 1] deg/s, at the middle a_theta, 2 episodes per cell (claim C3: violations at high
# a_f vs low a_f); a_theta is held at its centre to keep the evaluation to 10 episodes.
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
grid: {size: {a_f: 5, a_theta: 1}, episodes_per_cell: 2}
resources: {device: cpu, threads: 1}
priority: normal
