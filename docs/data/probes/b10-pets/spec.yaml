name: probe-b10-cartpole-pets
env: cartpole
methods:
- name: pets
  overrides: {}
- name: oracle
  overrides: {}
seeds:
- 13
- 14
- 15
- 16
- 17
- 18
- 19
- 20
- 21
- 22
- 23
- 24
- 25
- 26
- 27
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
  episodes_per_cell: 1
  sample_episodes: null
resources:
  device: cpu
  threads: 1
  queue: null
  timeout_s: null
priority: low
