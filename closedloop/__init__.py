"""Closed-loop evaluation in simulation (`iga eval sim`): the paper's success-rate table.

A stage after deploy/: it imports iga_jax, data (the scenes, the simulated executor) and deploy
(the controller, the planner, the sim adapter's waypoints).
"""
