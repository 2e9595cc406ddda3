name: paper-cartpole
env: cartpole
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
- name: maml-no-pretrain
  overrides: {}
- name: pcpo
  overrides:
    adapt_episodes: 200
- name: oracle
  overrides: {}
seeds: 5
episodes: null
preset: study
overrides:
  adapt_episodes: 20
grid:
  mode: grid
  size:
    l: 3
    p_m: 3
    c_m: 3
  axes: null
  episodes_per_cell: 1
  sample_episodes: null
resources:
  device: cpu
  threads: 1
  queue: null
  timeout_s: null
priority: normal
