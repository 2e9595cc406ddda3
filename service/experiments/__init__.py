"""Experiments: what a researcher submits (``spec``), stored as jobs (``submit``), and
submitted again without redoing finished work (``resubmit``).  Built on ``service.core``."""
