name: pilot-feeding-std-floor
env: feeding
methods:
- name: casrl
  overrides: {}
- name: pets
  overrides: {}
seeds: 2
episodes: null
preset: study
overrides:
  adapt_episodes: 20
  ensemble.input_std_floor: 0.05
  ensemble.delta_std_floor: 0.01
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
priority: normal
