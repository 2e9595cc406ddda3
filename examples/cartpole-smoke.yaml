# CASRL against PETS on the swing-up cart-pole, 2 seeds each, with the smoke preset:
# small enough to finish in a few minutes on a laptop.
#   casrl up            # in one terminal (or let the README's one-liner do it)
#   casrl submit examples/cartpole-smoke.yaml --wait
name: cartpole-smoke
env: cartpole
methods:
  - name: casrl
  - name: pets
seeds: 2
preset: smoke
episodes: 2
grid:
  size: 2
  episodes_per_cell: 1
resources:
  device: cpu
  threads: 1
priority: normal
