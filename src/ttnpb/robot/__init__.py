"""Robot backends behind one interface: the MuJoCo simulation (default) and the real myCobot 280."""

from ttnpb.robot.base import Observation, PoseTarget, Robot, RobotError

__all__ = ["Observation", "PoseTarget", "Robot", "RobotError"]
