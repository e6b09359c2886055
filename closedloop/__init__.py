"""Closed-loop evaluation in simulation (`iga eval sim`): the paper's success-rate table.

A stage after deploy/: it imports iga_jax, data (the scenes) and deploy (the controller, the
planner, the sim adapter's waypoints); the simulated executor (execute.py) is its own.
"""
