"""Results: what the stored rows say, computed on demand and cached per experiment.

``cache`` (the metric columns), ``aggregate`` and ``significance`` (statistics across
seeds), the answers the API serves, ``figures`` and ``exports`` (files), ``claims`` (the
paper's claims checked), ``transfer`` (an experiment as a tarball).  Built on ``service.core``.
"""
