# The method probe (docs/probes.md), batch 9 (if batch 8 makes H5 a candidate): H5, H1 with g's mean residual scaled by the evidence that h is wrong
# in this episode (anp.evidence_gate), against the oracle at batch 9's seeds (23-27).
name: probe-b9-cartpole-evidence-gate
env: cartpole
methods:
  - name: casrl
    overrides: {anp.replay_pretrain: true, anp.evidence_gate: true}   # H5 on top of H1
  - name: oracle
seeds: [23, 24, 25, 26, 27]
preset: study
overrides:
  adapt_episodes: 6
grid: {size: {l: 1, p_m: 3, c_m: 1}, episodes_per_cell: 1}
resources: {device: cpu, threads: 1}
priority: low
