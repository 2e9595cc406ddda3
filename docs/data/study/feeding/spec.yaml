env: feeding
episodes: null
grid:
  axes: null
  episodes_per_cell: 2
  mode: grid
  sample_episodes: null
  size:
    a_f: 5
    a_theta: 1
methods:
- name: casrl
  overrides: {}
- name: casrl-no-prior
  overrides: {}
- name: pets
  overrides: {}
name: paper-feeding
overrides:
  adapt_episodes: 20
preset: study
priority: normal
resources:
  device: cpu
  queue: null
  threads: 1
  timeout_s: null
seeds: 3
