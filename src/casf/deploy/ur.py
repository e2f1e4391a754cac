"""Streaming a flow policy to a Universal Robots arm through ur_rtde's servoJ.

One control period of dt = 1 / rate_hz (the ur_rtde servo loop)::

    t0 = control.initPeriod()
    q  = receive.getActualQ()                       (Q,)  measured joints [rad]
    safety: connected, not emergency / protective stopped, control script running
    a  = policy.act(observe(q), q, handler)         (1, O), (1, Q) -> (1, Q), float32, no grad
    check a finite, |a − a_prev| / dt <= velocity_limits per joint   (a_prev = q at step 0)
    control.servoJ(a, 0, 0, dt, lookahead_time, gain)
    control.waitPeriod(t0)

The time from the period's start to servoJ's return is logged per period (``RunResult.compute_seconds``):
a period whose work outlasts dt sends its target late (``RunResult.overruns``, and the run's message says
how many, the mean and the worst).

Every stop (the step budget spent, a failed check, an exception from the interface,
Ctrl-C) ends in ``servoStop`` — in a ``finally``, so also when the policy raises —
and, unless disabled, ``stopScript``; the run returns a :class:`RunResult` saying why.

Example, against the simulated interface of :mod:`casf.deploy.sim_rtde`::

    rtde = SimRTDE(sim)
    result = StreamingController(policy, handler, rtde, rtde, observe, ServoSettings(max_steps=500)).run()
    print(result.reason, result.message)
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np
import torch

# UR5e joint speed limits, base to wrist 3: 180 deg/s for every joint.
UR5E_VELOCITY_LIMITS = (math.pi,) * 6
# The fastest servo rate of a UR controller (e-Series; CB3 runs 125 Hz).
MAX_RATE_HZ = 500.0


@dataclass
class ServoSettings:
    """How the servo loop drives the arm; validated on construction.

    Args:
        rate_hz: control rate; servoJ's ``time`` is 1 / rate_hz. 125 Hz is the CB3 rate and the
            slowest one ur_rtde servos at by default; e-Series controllers accept up to 500 Hz.
        lookahead_time: servoJ's lookahead [s], in [0.03, 0.2] as URScript requires.
        gain: servoJ's proportional gain, in [100, 2000] as URScript requires.
        velocity_limits: per-joint speed limits [rad/s], (Q,); the run stops before commanding a
            target that moves faster. Default: the UR5e's, π rad/s for all six joints.
        max_steps: control periods to run before stopping with ``finished``.
        stop_deceleration: servoStop's ``a`` (ur_rtde's default 10.0).
        stop_script: call stopScript after servoStop (ur_rtde then needs ``reuploadScript()`` or
            a new RTDEControlInterface before the next run on the same connection).
    """

    rate_hz: float = 125.0
    lookahead_time: float = 0.1
    gain: float = 300.0
    velocity_limits: tuple[float, ...] = UR5E_VELOCITY_LIMITS
    max_steps: int = 1250
    stop_deceleration: float = 10.0
    stop_script: bool = True

    def __post_init__(self):
        if not 0.0 < self.rate_hz <= MAX_RATE_HZ:
            raise ValueError(
                f"ServoSettings.rate_hz must be in (0, {MAX_RATE_HZ:g}] Hz (UR controllers servo at up to 500 Hz), got {self.rate_hz}"
            )
        if not 0.03 <= self.lookahead_time <= 0.2:
            raise ValueError(f"ServoSettings.lookahead_time must be in [0.03, 0.2] s (URScript servoj), got {self.lookahead_time}")
        if not 100.0 <= self.gain <= 2000.0:
            raise ValueError(f"ServoSettings.gain must be in [100, 2000] (URScript servoj), got {self.gain}")
        self.velocity_limits = tuple(float(v) for v in self.velocity_limits)
        if not self.velocity_limits or not all(0.0 < v < math.inf for v in self.velocity_limits):
            raise ValueError(
                f"ServoSettings.velocity_limits must be one positive finite speed [rad/s] per joint, got {self.velocity_limits}"
            )
        if isinstance(self.max_steps, bool) or not isinstance(self.max_steps, int) or self.max_steps < 1:
            raise ValueError(f"ServoSettings.max_steps must be a positive integer, got {self.max_steps!r}")
        if not 0.0 < self.stop_deceleration < math.inf:
            raise ValueError(f"ServoSettings.stop_deceleration must be > 0 and finite, got {self.stop_deceleration}")

    @property
    def period(self) -> float:
        """dt = 1 / rate_hz [s], servoJ's ``time``."""
        return 1.0 / self.rate_hz


class StopReason(str, Enum):
    """Why a run ended."""

    FINISHED = "finished"  # max_steps periods done
    NAN_ACTION = "nan_action"  # the policy returned a non-finite target
    VELOCITY_LIMIT = "velocity_limit"  # a target would move a joint faster than its limit
    PROTECTIVE_STOP = "protective_stop"
    EMERGENCY_STOP = "emergency_stop"
    PROGRAM_STOPPED = "program_stopped"  # the control script is not running (or servoJ was refused)
    BAD_MEASUREMENT = "bad_measurement"  # getActualQ returned non-finite joints
    CONNECTION_LOST = "connection_lost"  # an interface call raised, or isConnected() is False
    USER_INTERRUPT = "user_interrupt"  # KeyboardInterrupt


@dataclass
class RunResult:
    """The outcome of :meth:`StreamingController.run`.

    ``commanded[i]`` is the target sent by the i-th servoJ, (steps, Q); ``measured[i]`` is the
    joint vector read before it, (M, Q) with M = steps, or steps + 1 when the stop was decided
    after a reading (a failed check on the action, an exception after getActualQ).
    """

    reason: StopReason
    steps: int
    message: str
    commanded: np.ndarray
    measured: np.ndarray
    compute_seconds: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (steps,): period start to servoJ's return
    period: float = math.inf  # dt [s]

    @property
    def overruns(self) -> int:
        """Periods whose work (reading, policy, handler, checks, servoJ) took longer than dt."""
        return int((self.compute_seconds > self.period).sum())


class _Stop(Exception):
    """Raised inside the loop to end the run with a reason."""

    def __init__(self, reason: StopReason, message: str):
        super().__init__(message)
        self.reason, self.message = reason, message


class StreamingController:
    """Runs ``policy.act`` in closed loop on the arm, one servoJ per period.

    Args:
        policy: has ``reset()`` and ``act(observation (1, O), start (1, Q), handler) -> (1, Q)``
            returning joint position targets [rad] (e.g. :class:`casf.policy.StreamingFlowPolicy`).
        handler: the constraint handler passed to every ``act``.
        control: an ``rtde_control.RTDEControlInterface`` or a stand-in with the same methods.
        receive: an ``rtde_receive.RTDEReceiveInterface`` or a stand-in (may be the same object).
        observe: maps the measured joints (Q,) to the policy's observation (O,), e.g. appending
            object positions.
        settings: rate, servoJ parameters, limits, step budget.
        clock: seconds, for the per-period compute times (default ``time.perf_counter``).
    """

    def __init__(
        self, policy: Any, handler: Any, control: Any, receive: Any, observe: Callable[[np.ndarray], np.ndarray], settings: ServoSettings,
        clock: Callable[[], float] = time.perf_counter,
    ):
        self.policy, self.handler = policy, handler
        self.control, self.receive = control, receive
        self.observe, self.settings = observe, settings
        self.clock = clock

    def run(self) -> RunResult:
        """Reset the policy, servo until a stop, always servoStop; the :class:`RunResult`."""
        commanded: list[np.ndarray] = []
        measured: list[np.ndarray] = []
        compute: list[float] = []
        self.policy.reset()
        try:
            self._loop(commanded, measured, compute)
            reason = StopReason.FINISHED
            message = f"{len(commanded)} steps at {self.settings.rate_hz:g} Hz"
        except _Stop as stop:
            reason, message = stop.reason, stop.message
        except KeyboardInterrupt:
            reason, message = StopReason.USER_INTERRUPT, f"stopped: interrupted by the user (Ctrl-C) after {len(commanded)} steps"
        finally:
            shutdown_failures = self._shutdown()
        q_dim = len(self.settings.velocity_limits)
        result = RunResult(
            reason,
            len(commanded),
            message,
            np.asarray(commanded, dtype=np.float64).reshape(-1, q_dim),
            np.asarray(measured, dtype=np.float64).reshape(-1, q_dim),
            np.asarray(compute, dtype=np.float64),
            self.settings.period,
        )
        if compute:
            result.message += (f"; work per period mean {1e3 * result.compute_seconds.mean():.1f} ms, worst "
                               f"{1e3 * result.compute_seconds.max():.1f} ms, {result.overruns} of {len(compute)} over the "
                               f"{1e3 * result.period:g} ms period")
        result.message += shutdown_failures
        return result

    def _loop(self, commanded: list[np.ndarray], measured: list[np.ndarray], compute: list[float]) -> None:
        """Servo for max_steps periods, appending to the logs; raises _Stop on a failed check."""
        s, ctl = self.settings, self.control
        dt = s.period
        previous = None
        for step in range(s.max_steps):
            t_start = self._io(ctl.initPeriod)
            began = self.clock()
            self._check_safety(step)
            q = self._read_q(step)
            measured.append(q)
            action = self._act(q)
            self._check_action(action, q if previous is None else previous, step)
            if self._io(ctl.servoJ, action.tolist(), 0.0, 0.0, dt, s.lookahead_time, s.gain) is False:
                raise _Stop(
                    StopReason.PROGRAM_STOPPED, f"stopped at step {step}: the controller refused servoJ (control script not running)"
                )
            compute.append(self.clock() - began)
            commanded.append(action)
            previous = action
            self._io(ctl.waitPeriod, t_start)

    def _io(self, method: Callable, *args):
        """Call an interface method; RuntimeError / OSError (ur_rtde's lost connection) -> _Stop."""
        try:
            return method(*args)  # positional: ur_rtde's bindings name no arguments
        except (RuntimeError, OSError) as err:
            name = getattr(method, "__name__", "an RTDE call")
            raise _Stop(
                StopReason.CONNECTION_LOST, f"stopped: {name} failed, connection to the robot lost? ({type(err).__name__}: {err})"
            ) from err

    def _check_safety(self, step: int) -> None:
        """Stop unless both interfaces are connected, the arm is not stopped, the script runs."""
        recv, ctl = self.receive, self.control
        recv_ok, ctl_ok = self._io(recv.isConnected), self._io(ctl.isConnected)
        if not (recv_ok and ctl_ok):
            raise _Stop(
                StopReason.CONNECTION_LOST,
                f"stopped at step {step}: RTDE connection lost (receive connected: {recv_ok}, control connected: {ctl_ok})",
            )
        if self._io(recv.isEmergencyStopped):
            mode = self._io(recv.getSafetyMode)
            raise _Stop(StopReason.EMERGENCY_STOP, f"stopped at step {step}: the robot is emergency stopped (safety mode {mode})")
        if self._io(recv.isProtectiveStopped):
            mode = self._io(recv.getSafetyMode)
            raise _Stop(
                StopReason.PROTECTIVE_STOP,
                f"stopped at step {step}: the robot is in a protective stop (safety mode {mode}); clear it on the teach pendant",
            )
        if not self._io(ctl.isProgramRunning):
            raise _Stop(StopReason.PROGRAM_STOPPED, f"stopped at step {step}: the control script is not running on the controller")

    def _read_q(self, step: int) -> np.ndarray:
        """The measured joints (Q,), float64; wrong length -> ValueError, non-finite -> _Stop."""
        q = np.asarray(self._io(self.receive.getActualQ), dtype=np.float64).reshape(-1)
        q_dim = len(self.settings.velocity_limits)
        if q.shape != (q_dim,):
            raise ValueError(f"getActualQ returned {q.shape[0]} joints but ServoSettings.velocity_limits has {q_dim}")
        if not np.isfinite(q).all():
            raise _Stop(StopReason.BAD_MEASUREMENT, f"stopped at step {step}: getActualQ returned non-finite joints {q.tolist()}")
        return q

    def _act(self, q: np.ndarray) -> np.ndarray:
        """The policy's next target (Q,) float64 from the measured joints (Q,), in the policy's dtype (float32 default)."""
        device, dtype = _device_and_dtype(self.policy)
        obs = torch.as_tensor(np.asarray(self.observe(q)), dtype=dtype, device=device).reshape(1, -1)  # (1, O)
        start = torch.as_tensor(q, dtype=dtype, device=device).reshape(1, -1)  # (1, Q)
        with torch.inference_mode():  # bookkeeping-free torch (~15 % of a shaped control step at batch 1)
            action = self.policy.act(obs, start, self.handler)
        if tuple(action.shape) != tuple(start.shape):
            raise ValueError(f"policy.act must return a (1, Q) = {tuple(start.shape)} joint target, got shape {tuple(action.shape)}")
        return action.detach().to("cpu", torch.float64).numpy().reshape(-1)

    def _check_action(self, action: np.ndarray, previous: np.ndarray, step: int) -> None:
        """Stop on a non-finite target or one that moves a joint faster than its limit."""
        if not np.isfinite(action).all():
            raise _Stop(StopReason.NAN_ACTION, f"stopped at step {step}: the policy returned a non-finite action {action.tolist()}")
        speed = np.abs(action - previous) / self.settings.period  # (Q,) rad/s
        limits = np.asarray(self.settings.velocity_limits)
        excess = speed / limits
        joint = int(np.argmax(excess))
        if excess[joint] > 1.0:
            raise _Stop(
                StopReason.VELOCITY_LIMIT,
                f"stopped at step {step}: action for joint {joint} moves at {speed[joint]:.2f} rad/s > limit {limits[joint]:.2f} rad/s",
            )

    def _shutdown(self) -> str:
        """servoStop, then stopScript if set; never raises; failures as text to append to the message."""
        notes = ""
        calls = [("servoStop", (self.settings.stop_deceleration,))] + ([("stopScript", ())] if self.settings.stop_script else [])
        for name, args in calls:
            try:
                getattr(self.control, name)(*args)
            except Exception as err:  # noqa: BLE001 -- the run is over: report, never mask the stop reason
                notes += f"; {name} failed ({type(err).__name__}: {err})"
        return notes


def _device_and_dtype(policy: Any) -> tuple[torch.device, torch.dtype]:
    """The device and dtype of the policy's first parameter (CPU, float32 for a policy without parameters)."""
    params = getattr(policy, "parameters", None)
    first = next(iter(params()), None) if callable(params) else None
    return (first.device, first.dtype) if first is not None else (torch.device("cpu"), torch.float32)


def connect_ur(host: str) -> tuple[Any, Any]:
    """(RTDEControlInterface, RTDEReceiveInterface) connected to the controller at ``host``.

    ur_rtde is imported here only; without it, ValueError naming the extra to install.
    A failed connection raises ConnectionError (the control interface is closed again if
    only the receive interface failed).
    """
    try:
        import rtde_control
        import rtde_receive
    except ImportError as err:
        raise ValueError("ur-rtde is not installed: pip install 'casf[ur]'") from err
    try:
        control = rtde_control.RTDEControlInterface(host)
    except RuntimeError as err:
        raise ConnectionError(f"could not open the RTDE control interface at {host}: {err}") from err
    try:
        receive = rtde_receive.RTDEReceiveInterface(host)
    except RuntimeError as err:
        control.disconnect()
        raise ConnectionError(f"could not open the RTDE receive interface at {host}: {err}") from err
    return control, receive
