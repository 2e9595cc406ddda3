name: probe-b12-cartpole-pets
env: cartpole
methods:
- name: pets
  overrides: {}
- name: oracle
  overrides: {}
seeds:
- 28
- 29
- 30
- 31
- 32
episodes: null
preset: study
overrides:
  adapt_episodes: 6
grid:
  mode: grid
  size:
    l: 1
    p_m: 3
    c_m: 1
  axes: null
  episodes_per_cell: 3
  sample_episodes: null
resources:
  device: cpu
  threads: 1
  queue: null
  timeout_s: null
priority: normal
