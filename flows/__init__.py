"""Prefect tasks, flows and the command line (import name ``depthsync_flows``)."""
