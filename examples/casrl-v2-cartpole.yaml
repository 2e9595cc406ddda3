# CASRL v2 on the cart-pole: the study preset plus what the probes adopted (docs/probes.md), against
# PETS and the oracle at the same seeds. The issue's target study; its raw export belongs under docs/data/casrl-v2/.
#   casrl up --workers 2 --submit examples/casrl-v2-cartpole.yaml      (or: casrl submit ... --wait)
# Adopted so far: anp.replay_pretrain (batch 3: +0.445 normalized evaluation return, p = 0.010, n = 5).
# Not adopted: the prior constraint off (batch 5: p = 0.163; batch 6 at fresh seeds: p = 0.86). The study's rule
# (docs/probes.md, "The casrl-v2 study") was written before its CASRL jobs ran; its PETS and oracle jobs went first.
# Budget: 40 adaptive episodes, the least the issue accepts; the paper trains 100. Each job
# pre-trains once per seed (the pre-training cache). Evaluation is the study's 3 x 3 x 3 grid,
# played in lockstep (docs/lockstep.md). Measured (2026-12-24, start to finish of each job beside a second
# worker): a CASRL job 22.3-25.0 min on an AMD EPYC with AVX-512, pre-training included; PETS 4.9-8.1 min
# there and 22.6-29.5 min on the AVX2 host that ran seeds 0 and 1. Outcome: docs/probes.md, "The casrl-v2 study".
name: casrl-v2-cartpole
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true}   # adopted in batch 3 of the probes
  - name: pets
  - name: oracle
seeds: 5
preset: study
overrides:
  adapt_episodes: 40
grid: {size: {l: 3, p_m: 3, c_m: 3}, episodes_per_cell: 1, lockstep: true}
resources: {device: cpu, threads: 1}
priority: normal
