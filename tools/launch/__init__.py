"""Orchestration: spawning, supervising and isolating the node processes (launcher, containers, network
namespaces, user-mode Linux, process faults, soak runs)."""
