"""RQ workers for the experiment service: the job, its heartbeat, sinks, the reaper.

Nothing here initialises CUDA at import time: the worker parent forks a work-horse per
job, and the device is chosen inside that child.
"""
