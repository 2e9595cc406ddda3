# The paper's cart-pole study (issue: the five claims, reproduced through the service).
# Every method, 5 seeds, the same 20 adaptive episodes and the same planner for all, except
# PCPO, which (like the paper) gets its own larger budget and is reported at its converged value.
#   casrl up --workers 2 --submit examples/paper-cartpole.yaml      (or: casrl submit ... --wait)
# Submitting it again runs only what is missing: finished jobs are kept, failed and cancelled
# ones resume from their checkpoints (docs/service.md, "Resubmission").
# Budget: 8 methods x 5 seeds = 40 jobs, and 5 cheap oracle jobs (no pre-training, no learning); per job 15 pre-training + 20 adaptive (PCPO 200)
# + 27 evaluation episodes of 200 steps. Measure one job's wall time before sizing the run.
# Evaluation grid: 3 x 3 x 3 over T_adapt = [0.2, 1.0]^3 (l, p_m, c_m): both ends of every
# parameter, so the 8 corners of T_adapt and its centre are cells (claim C3: corners vs centre).
name: paper-cartpole
env: cartpole
methods:
  - name: casrl
  - name: casrl-no-prior
  - name: casrl-no-pretrain
  - name: casrl-no-prioritized
  - name: pets
  - name: maml
  - name: maml-no-pretrain           # the paper's Fig. 6 baseline for C4 ("especially for CASRL"); added after the first 35 jobs
  - name: pcpo
    overrides: {adapt_episodes: 200}   # PCPO's own budget; the others keep the 20 below
  - name: oracle                     # the ceiling: the same planner on the true dynamics, on the same draws; added after the 40 jobs above
seeds: 5
# the study preset: the paper's settings plus the deviations in docs/deviations.md (iCEM planner), the same for every method
preset: study
overrides:
  adapt_episodes: 20                   # not `episodes:`, which would also override PCPO's budget
grid: {size: {l: 3, p_m: 3, c_m: 3}, episodes_per_cell: 1}
resources: {device: cpu, threads: 1}
priority: normal
