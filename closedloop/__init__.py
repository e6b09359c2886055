"""Evaluation: the closed loop in simulation (`iga eval sim`, the paper's success-rate table) and `iga eval`.

The last stage: it imports iga_jax, data (the scenes), train (the offline metrics of `iga eval`,
cli_eval.py, and their report section), and deploy (the controller, the planner, the sim adapter's
waypoints); the simulated executor (execute.py) is its own.
"""
