# A pilot, not part of the paper's study: does flooring h's normaliser stds fix h on feeding?
# The feeding study's h standardises each input by its std over T_pre, where the patient's
# head does not move: head-pose stds are 1e-4 to 1e-3, so an ordinary head movement in
# T_adapt is hundreds of sigmas for h (and for g, which reads h's standardised inputs and
# predicts residuals in h's standardised targets). anp.input_clip bounds what g sees; these
# floors treat the cause, in h, for every method that uses h (PETS too).
# The floors were read off a feeding checkpoint's normalisers, not tuned on results: every
# input that varies in T_pre has std >= 0.128 and every per-step change >= 0.020, so floors of
# 0.05 and 0.01 touch only the static head dimensions (<= 1.2e-3).
# Compare with the same seeds of the feeding re-run (examples/paper-feeding.yaml, which has
# the same settings without the floors): the same seeds meet the same episodes.
# Budget: 2 methods x 2 seeds = 4 jobs, each as a paper-feeding job (15 + 20 + 10 episodes).
# Result (docs/results.md, "A pilot: h's normaliser floors"): not adopted; the floors stay off.
name: pilot-feeding-std-floor
env: feeding
methods:
  - name: casrl
  - name: pets
seeds: 2
preset: study
overrides:
  adapt_episodes: 20
  ensemble.input_std_floor: 0.05
  ensemble.delta_std_floor: 0.01
grid: {size: {a_f: 5, a_theta: 1}, episodes_per_cell: 2}
resources: {device: cpu, threads: 1}
priority: normal
