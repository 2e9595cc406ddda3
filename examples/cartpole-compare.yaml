# Every method on the swing-up cart-pole, 3 seeds, one episode budget (docs/results.md).
# A reduced planner (population 40, 5 particles, horizon 15) and 2 adaptive episodes keep
# 21 jobs within about half an hour on 2 cores: a first comparison, not the paper's budget.
#   casrl up --workers 2 --submit examples/cartpole-compare.yaml
name: cartpole-compare
env: cartpole
methods:
  - name: casrl
  - name: casrl-no-prior
  - name: casrl-no-pretrain
  - name: casrl-no-prioritized
  - name: pets
  - name: maml
  - name: pcpo
seeds: 3
preset: paper
episodes: 2
overrides:
  cem.population: 40
  cem.elites: 4
  cem.iterations: 3
  planner.particles: 5
  planner.horizon: 15
  pretrain.random_episodes: 10
  pretrain.mpc_episodes: 1
  ensemble.max_grad_steps: 1000
  anp.sample_noise: false
grid: {size: {l: 2, p_m: 1, c_m: 1}, episodes_per_cell: 1}
resources: {device: cpu, threads: 1}
priority: normal
