"""A simulated stand-in for ur_rtde's control and receive interfaces, over a joint-space simulator.

The simulator is duck-typed (e.g. ``casf.arm.sim.ArmSim``)::

    sim.dt                      control period [s] advanced by one step()
    sim.q(), sim.qd()           measured joint positions / velocities, (Q,)
    sim.command(q_target)       set the joint position target, (Q,)
    sim.step()                  advance physics by sim.dt

One :class:`SimRTDE` serves as both the control and the receive interface. There is no wall
clock: ``servoJ(q, ..., time, ...)`` sets the target and steps the simulator time / sim.dt
times (``time`` must be a positive whole multiple of sim.dt, else ValueError), and
``initPeriod`` / ``waitPeriod`` only mark the period. Faults are injected by flags:
``triggerProtectiveStop()`` (as on the real interface), ``emergency_stopped = True``,
``connected = False`` (then every call but isConnected raises RuntimeError, as ur_rtde
does on a lost connection). Every call is recorded in ``calls`` as (name, args).
"""

from __future__ import annotations

from datetime import timedelta
from typing import Any

import numpy as np

# UR safety modes (getSafetyMode)
SAFETY_NORMAL = 1
SAFETY_PROTECTIVE_STOP = 3
SAFETY_ROBOT_EMERGENCY_STOP = 7


class SimRTDE:
    """The subset of RTDEControlInterface and RTDEReceiveInterface that the controller uses.

    Args:
        sim: the simulator (see the module docstring).

    Example::

        rtde = SimRTDE(sim)
        t0 = rtde.initPeriod()
        rtde.servoJ(rtde.getActualQ(), 0.0, 0.0, sim.dt, 0.1, 300)
        rtde.waitPeriod(t0)
    """

    def __init__(self, sim: Any):
        self.sim = sim
        self.time = 0.0  # simulated seconds advanced by servoJ
        self.connected = True
        self.program_running = True
        self.protective_stopped = False
        self.emergency_stopped = False
        self.calls: list[tuple[str, tuple]] = []

    def _record(self, name: str, *args) -> None:
        """Log the call; RuntimeError if the connection is down."""
        self.calls.append((name, args))
        if not self.connected:
            raise RuntimeError(f"SimRTDE.{name}: not connected to the (simulated) robot")

    def calls_to(self, name: str) -> list[tuple]:
        """The argument tuples of every recorded call to ``name``, in order."""
        return [args for called, args in self.calls if called == name]

    # control interface

    def initPeriod(self) -> timedelta:
        """The start of a control period: the simulated time."""
        self._record("initPeriod")
        return timedelta(seconds=self.time)

    def waitPeriod(self, t_start: timedelta) -> None:
        """No-op: servoJ already advanced the simulator by the period."""
        self._record("waitPeriod", t_start)

    def servoJ(self, q: list[float], speed: float, acceleration: float, time: float, lookahead_time: float, gain: float) -> bool:
        """Set the joint target (Q,) and step the simulator time / sim.dt times; False if the script is not running."""
        self._record("servoJ", list(q), speed, acceleration, time, lookahead_time, gain)
        target = np.asarray(q, dtype=np.float64)
        if target.shape != np.shape(self.sim.q()) or not np.isfinite(target).all():
            raise ValueError(f"servoJ: q must be {np.shape(self.sim.q())[0]} finite joint positions, got {list(q)}")
        if not 0.03 <= lookahead_time <= 0.2:
            raise ValueError(f"servoJ: lookahead_time must be in [0.03, 0.2] s, got {lookahead_time}")
        if not 100 <= gain <= 2000:
            raise ValueError(f"servoJ: gain must be in [100, 2000], got {gain}")
        n = round(time / self.sim.dt)
        if n < 1 or abs(n * self.sim.dt - time) > 1e-9 * max(1.0, time):
            raise ValueError(f"servoJ: time must be a positive whole multiple of sim.dt = {self.sim.dt}, got {time}")
        if not self.program_running:
            return False
        self.sim.command(target)
        for _ in range(n):
            self.sim.step()
        self.time += n * self.sim.dt
        return True

    def servoStop(self, a: float = 10.0) -> bool:
        """Leave servo mode: hold the measured position."""
        self._record("servoStop", a)
        self.sim.command(np.asarray(self.sim.q(), dtype=np.float64))
        return True

    def stopScript(self) -> None:
        """Terminate the (simulated) control script: later servoJ calls return False."""
        self._record("stopScript")
        self.program_running = False

    def isProgramRunning(self) -> bool:
        self._record("isProgramRunning")
        return self.program_running

    def triggerProtectiveStop(self) -> bool:
        """Enter a protective stop: the controller halts the script, as a real one does."""
        self._record("triggerProtectiveStop")
        self.protective_stopped, self.program_running = True, False
        return True

    # receive interface (isConnected serves both)

    def isConnected(self) -> bool:
        self.calls.append(("isConnected", ()))
        return self.connected

    def getActualQ(self) -> list[float]:
        self._record("getActualQ")
        return [float(v) for v in self.sim.q()]

    def getActualQd(self) -> list[float]:
        self._record("getActualQd")
        return [float(v) for v in self.sim.qd()]

    def isProtectiveStopped(self) -> bool:
        self._record("isProtectiveStopped")
        return self.protective_stopped

    def isEmergencyStopped(self) -> bool:
        self._record("isEmergencyStopped")
        return self.emergency_stopped

    def getSafetyMode(self) -> int:
        """1 normal, 3 protective stop, 7 robot emergency stop (UR's safety mode numbers)."""
        self._record("getSafetyMode")
        if self.emergency_stopped:
            return SAFETY_ROBOT_EMERGENCY_STOP
        return SAFETY_PROTECTIVE_STOP if self.protective_stopped else SAFETY_NORMAL
