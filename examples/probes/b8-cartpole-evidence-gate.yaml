# The method probe (docs/probes.md), batch 8: H5, H1 with g's mean residual scaled by the evidence that h is wrong
# in this episode (anp.evidence_gate), against the oracle at batch 8's seeds (18-22).
name: probe-b8-cartpole-evidence-gate
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true, anp.evidence_gate: true}   # H5 on top of H1
  - name: oracle
seeds: [18, 19, 20, 21, 22]
preset: study
overrides:
  adapt_episodes: 6
grid: {size: {l: 1, p_m: 3, c_m: 1}, episodes_per_cell: 1}
resources: {device: cpu, threads: 1}
priority: normal
