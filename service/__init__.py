"""The experiment service: HTTP API, CLI, and the local stack around the casrl library."""
