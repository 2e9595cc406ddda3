env: cartpole
episodes: null
grid:
  axes: null
  episodes_per_cell: 1
  mode: grid
  sample_episodes: null
  size:
    c_m: 3
    l: 3
    p_m: 3
methods:
- name: casrl
  overrides: {}
- name: casrl-no-prior
  overrides: {}
- name: casrl-no-pretrain
  overrides: {}
- name: casrl-no-prioritized
  overrides: {}
- name: pets
  overrides: {}
- name: maml
  overrides: {}
- name: pcpo
  overrides:
    adapt_episodes: 200
name: paper-cartpole
overrides:
  adapt_episodes: 20
preset: study
priority: normal
resources:
  device: cpu
  queue: null
  threads: 1
  timeout_s: null
seeds: 5
