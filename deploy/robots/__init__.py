"""Robot adapters behind one small interface: `waypoints(action)` and `Robot.execute(waypoints)`.

    ur5   real UR robots through ur-rtde (`pip install 'iga-jax[robot]'`); `dry_run` prints only
    sim   any simulator backend with move_linear / set_gripper (the PyBullet evaluation plugs in here)
"""

from iga_jax.deploy.robots.base import ProtectiveStop, Robot, Waypoint, run_path, tool_rotvec, waypoints

__all__ = ["ProtectiveStop", "Robot", "Waypoint", "run_path", "tool_rotvec", "waypoints", "make_robot"]


def make_robot(name: str, **kw) -> Robot:
    """'ur5' or 'sim' (the sim adapter needs a backend object: `SimRobot(backend)`)."""
    if name == "ur5":
        from iga_jax.deploy.robots.ur5 import UR5

        return UR5(**kw)
    if name == "sim":
        from iga_jax.deploy.robots.sim import SimRobot

        return SimRobot(**kw)
    from iga_jax.errors import ConfigError

    raise ConfigError(f"--robot: expected ur5 or sim, found {name!r}")
