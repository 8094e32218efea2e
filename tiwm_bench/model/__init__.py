"""The TIWM planner (paper §III) and what defines a run of it: the network, its losses, variants and profiles.

The data flow and the choices the paper leaves open are in docs/model.md.
"""
