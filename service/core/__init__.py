"""The service core: what the API, the experiments, the results and the workers share.

Settings, the database (models, migrations, the job state machine, fencing, events,
stored records and read queries), the artifact root, the Redis queue and presence, the
reaper, and the job's contract (``contract``: a ``casrl.RunSpec``, its resolved config
and run key).  It imports only ``casrl``; nothing here knows the HTTP API or the CLI.
"""
