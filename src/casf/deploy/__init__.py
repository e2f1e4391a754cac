"""Running a policy on a real arm: the servo loop for Universal Robots (ur_rtde) and a simulated interface."""

from casf.deploy.sim_rtde import SimRTDE
from casf.deploy.ur import UR5E_VELOCITY_LIMITS, RunResult, ServoSettings, StopReason, StreamingController, connect_ur

__all__ = ["UR5E_VELOCITY_LIMITS", "RunResult", "ServoSettings", "SimRTDE", "StopReason", "StreamingController", "connect_ur"]
