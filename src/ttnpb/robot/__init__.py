"""Robot backends behind one interface: the MuJoCo simulation (default) and the real myCobot 280.

Pose targets (:class:`ttnpb.arm.pose.PoseTarget`) belong to the arm model below this package.
"""

from ttnpb.robot.base import Observation, Robot, RobotError

__all__ = ["Observation", "Robot", "RobotError"]
