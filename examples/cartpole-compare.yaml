# Every method on the swing-up cart-pole, 3 seeds, one episode budget (docs/results.md).
# A reduced planner (population 60, 5 particles, horizon 15) keeps 21 jobs within an hour on 2 cores.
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
episodes: 5
overrides:
  cem.population: 60
  cem.elites: 6
  cem.iterations: 3
  planner.particles: 5
  planner.horizon: 15
  pretrain.random_episodes: 15
  pretrain.mpc_episodes: 2
  ensemble.max_grad_steps: 3000
  anp.sample_noise: false
grid: {size: 2, episodes_per_cell: 1}
resources: {device: cpu, threads: 1}
priority: normal
