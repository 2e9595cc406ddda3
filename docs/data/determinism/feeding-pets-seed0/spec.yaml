name: replicate-feeding-pets-seed0
env: feeding
methods:
- name: pets
  overrides: {}
seeds:
- 0
episodes: null
preset: study
overrides:
  adapt_episodes: 20
grid:
  mode: grid
  size:
    a_f: 5
    a_theta: 1
  axes: null
  episodes_per_cell: 2
  sample_episodes: null
resources:
  device: cpu
  threads: 1
  queue: null
  timeout_s: null
priority: high
