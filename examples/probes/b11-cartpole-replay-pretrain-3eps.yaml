# The method probe (docs/probes.md), batch 11: a diagnostic, not a variant. H1 at batch 8's seeds (18-22) and schedule,
# with three evaluation episodes per cell instead of one, against the oracle on the same episodes. Is a seed's
# success or failure at the light-pole cell (p_m = 0.2) a property of its trained model, or of the one episode?
name: probe-b11-cartpole-replay-pretrain-3eps
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true}   # H1, as in batch 8's base arm
  - name: oracle
seeds: [18, 19, 20, 21, 22]   # batch 8
preset: study
overrides:
  adapt_episodes: 6
grid: {size: {l: 1, p_m: 3, c_m: 1}, episodes_per_cell: 3}   # l = c_m = 0.6, p_m in {0.2, 0.6, 1.0}, 3 episodes each
resources: {device: cpu, threads: 1}
priority: low
