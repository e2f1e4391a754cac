"""The UR servo loop against stand-ins: a first-order joint simulator behind SimRTDE, scripted policies, injected faults."""

import math
import sys
import types

import numpy as np
import pytest
import torch

from casf.deploy import UR5E_VELOCITY_LIMITS, ServoSettings, SimRTDE, StopReason, StreamingController, connect_ur

Q = 6
HANDLER = object()  # passed through to policy.act untouched


class FirstOrderSim:
    """q moves a fraction alpha of the way to the target every step of dt."""

    def __init__(self, q0, dt=0.008, alpha=0.5):
        self.dt, self.alpha = dt, alpha
        self._q = np.array(q0, dtype=np.float64)
        self._qd = np.zeros_like(self._q)
        self.target = self._q.copy()
        self.steps = 0

    def q(self):
        return self._q.copy()

    def qd(self):
        return self._qd.copy()

    def command(self, q_target):
        self.target = np.array(q_target, dtype=np.float64)

    def step(self):
        new = self._q + self.alpha * (self.target - self._q)
        self._qd = (new - self._q) / self.dt
        self._q = new
        self.steps += 1


class StepPolicy:
    """Moves the measured joints toward ``goal`` by at most ``step`` rad per call; ``on_call[k]`` runs at call k."""

    def __init__(self, goal, step=0.005, on_call=None):
        self.goal = torch.as_tensor(goal, dtype=torch.float32).reshape(1, -1)
        self.step, self.on_call = step, on_call or {}
        self.calls, self.returned, self.resets = [], [], 0

    def reset(self):
        self.resets += 1

    def act(self, observation, start, handler):
        k = len(self.calls)
        self.calls.append((observation.clone(), start.clone(), handler, torch.is_grad_enabled()))
        action = start + (self.goal - start).clamp(-self.step, self.step)
        if k in self.on_call:
            action = self.on_call[k](action)
        self.returned.append(action)
        return action


def nan_joint(action):
    action = action.clone()
    action[0, 2] = float("nan")
    return action


def raise_(exc):
    def hook(action):
        raise exc

    return hook


class FaultyRTDE(SimRTDE):
    """SimRTDE whose ``faults[k]`` fires when the k-th getActualQ is read (k from 0)."""

    def __init__(self, sim, faults):
        super().__init__(sim)
        self.faults, self.reads = faults, 0

    def getActualQ(self):
        fault = self.faults.get(self.reads)
        self.reads += 1
        if fault == "runtime_error":
            raise RuntimeError("RTDE receive timeout")
        if fault == "nan":
            return [float("nan")] * Q
        return super().getActualQ()

    def isProtectiveStopped(self):
        if self.faults.get(self.reads) == "protective":
            self.triggerProtectiveStop()
        return super().isProtectiveStopped()

    def isEmergencyStopped(self):
        if self.faults.get(self.reads) == "emergency":
            self.emergency_stopped = True
        return super().isEmergencyStopped()

    def isConnected(self):
        if self.faults.get(self.reads) == "disconnect":
            self.connected = False
        return super().isConnected()


def observe(q):
    return np.concatenate([q, [0.3, -0.2]])  # joints + a fixed object position, O = Q + 2


def make(policy=None, faults=None, q0=None, **settings):
    settings.setdefault("max_steps", 20)
    s = ServoSettings(**settings)
    sim = FirstOrderSim(np.zeros(Q) if q0 is None else q0, dt=s.period)
    rtde = FaultyRTDE(sim, faults or {})
    policy = policy or StepPolicy(goal=np.full(Q, 0.5))
    return StreamingController(policy, HANDLER, rtde, rtde, observe, s), rtde, policy, sim


def test_settings_defaults():
    s = ServoSettings()
    assert s.rate_hz == 125 and s.period == pytest.approx(0.008)
    assert s.lookahead_time == 0.1 and s.gain == 300
    assert s.velocity_limits == UR5E_VELOCITY_LIMITS == (math.pi,) * 6
    assert ServoSettings(velocity_limits=[1, 2]).velocity_limits == (1.0, 2.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"rate_hz": 0}, r"rate_hz must be in \(0, 500\] Hz .*, got 0$"),
        ({"rate_hz": 501}, r"rate_hz must be in \(0, 500\] Hz .*, got 501$"),
        ({"rate_hz": float("nan")}, r"rate_hz must be in \(0, 500\] Hz .*, got nan$"),
        ({"lookahead_time": 0.02}, r"lookahead_time must be in \[0.03, 0.2\] s .*, got 0.02$"),
        ({"lookahead_time": 0.25}, r"lookahead_time must be in \[0.03, 0.2\] s .*, got 0.25$"),
        ({"gain": 99}, r"gain must be in \[100, 2000\] .*, got 99$"),
        ({"gain": 2001}, r"gain must be in \[100, 2000\] .*, got 2001$"),
        ({"velocity_limits": ()}, r"velocity_limits must be one positive finite speed \[rad/s\] per joint, got \(\)$"),
        ({"velocity_limits": (1.0, -1.0)}, r"velocity_limits must be one positive finite speed .*, got \(1.0, -1.0\)$"),
        ({"velocity_limits": (1.0, float("inf"))}, r"velocity_limits must be one positive finite speed .*, got \(1.0, inf\)$"),
        ({"max_steps": 0}, r"max_steps must be a positive integer, got 0$"),
        ({"max_steps": 2.0}, r"max_steps must be a positive integer, got 2.0$"),
        ({"max_steps": True}, r"max_steps must be a positive integer, got True$"),
        ({"stop_deceleration": 0.0}, r"stop_deceleration must be > 0 and finite, got 0.0$"),
    ],
)
def test_settings_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ServoSettings(**kwargs)


def test_finished_after_max_steps_with_servoj_arguments():
    ctl, rtde, policy, sim = make(max_steps=30, rate_hz=100, lookahead_time=0.05, gain=500)
    result = ctl.run()
    assert result.reason is StopReason.FINISHED and result.steps == 30
    assert result.commanded.shape == (30, Q) and result.measured.shape == (30, Q)
    servoj = rtde.calls_to("servoJ")
    assert len(servoj) == 30
    for (q, speed, acc, time, lookahead, gain), cmd in zip(servoj, result.commanded):
        assert (speed, acc, time, lookahead, gain) == (0.0, 0.0, 0.01, 0.05, 500)
        assert q == pytest.approx(cmd.tolist())
    assert sim.steps == 30  # time = 1/rate = sim.dt: one physics step per period
    assert rtde.calls_to("servoStop") == [(10.0,)] and rtde.calls_to("stopScript") == [()]
    assert len(rtde.calls_to("initPeriod")) == len(rtde.calls_to("waitPeriod")) == 30
    names = [name for name, _ in rtde.calls]
    first = names[: names.index("waitPeriod") + 1]
    assert first[0] == "initPeriod" and first.index("getActualQ") < first.index("servoJ") < first.index("waitPeriod")
    assert names[-2:] == ["servoStop", "stopScript"]
    assert policy.resets == 1
    assert np.all(np.diff(result.measured[:, 0]) > 0)  # the arm moved toward the goal


def test_work_per_period_is_logged_and_overruns_counted():
    """A clock read at each period's start and after its servoJ: 2, 12 and 3 ms of work in 8 ms periods."""
    ticks = iter([0.0, 0.002, 1.0, 1.012, 2.0, 2.003])
    ctl, rtde, policy, sim = make(max_steps=3)  # 125 Hz: dt = 8 ms
    ctl.clock = lambda: next(ticks)
    result = ctl.run()
    assert result.compute_seconds == pytest.approx([0.002, 0.012, 0.003]) and result.period == pytest.approx(0.008)
    assert result.overruns == 1
    assert "work per period mean 5.7 ms, worst 12.0 ms, 1 of 3 over the 8 ms period" in result.message


def test_policy_gets_measured_joints_in_float32_without_grad():
    ctl, _, policy, _ = make(max_steps=5)
    result = ctl.run()
    for (obs, start, handler, grad), q in zip(policy.calls, result.measured):
        assert obs.dtype == start.dtype == torch.float32
        assert obs.shape == (1, Q + 2) and start.shape == (1, Q)
        assert start[0].numpy() == pytest.approx(q) and obs[0, Q:].tolist() == pytest.approx([0.3, -0.2])
        assert handler is HANDLER and grad is False
    np.testing.assert_allclose(result.commanded[0], np.full(Q, 0.005), atol=1e-7)


def test_nan_action_stops_before_commanding_it():
    ctl, rtde, _, _ = make(StepPolicy(np.full(Q, 0.5), on_call={7: nan_joint}))
    result = ctl.run()
    assert result.reason is StopReason.NAN_ACTION and result.steps == 7
    assert "non-finite action" in result.message and "step 7" in result.message
    assert len(rtde.calls_to("servoJ")) == 7 and all(np.isfinite(q).all() for q, *_ in rtde.calls_to("servoJ"))
    assert rtde.calls_to("servoStop") == [(10.0,)]
    assert result.measured.shape == (8, Q)


def test_velocity_limit_names_joint_and_speed():
    policy = StepPolicy(np.full(Q, 0.5), step=0.001)

    def jump(action):
        action = policy.returned[-1].clone()  # the last command
        action[0, 3] += 4.2 * 0.008  # 4.2 rad/s on joint 3
        return action

    policy.on_call = {4: jump}
    ctl, rtde, _, _ = make(policy)
    result = ctl.run()
    assert result.reason is StopReason.VELOCITY_LIMIT and result.steps == 4
    assert "action for joint 3 moves at 4.20 rad/s > limit 3.14 rad/s" in result.message
    assert len(rtde.calls_to("servoJ")) == 4 and rtde.calls_to("servoStop") == [(10.0,)]


def test_velocity_limit_on_first_step_is_measured_against_measured_joints():
    ctl, rtde, _, _ = make(StepPolicy(np.full(Q, 1.0), step=0.03), velocity_limits=(3.0,) * Q)  # 0.03 / 0.008 = 3.75 rad/s
    result = ctl.run()
    assert result.reason is StopReason.VELOCITY_LIMIT and result.steps == 0
    assert "joint 0 moves at 3.75 rad/s > limit 3.00" in result.message
    assert rtde.calls_to("servoJ") == [] and rtde.calls_to("servoStop") == [(10.0,)]


def test_within_limit_is_not_stopped():
    ctl, _, _, _ = make(StepPolicy(np.full(Q, 1.0), step=0.02), velocity_limits=(3.0,) * Q)  # 2.5 rad/s
    assert ctl.run().reason is StopReason.FINISHED


@pytest.mark.parametrize(
    "fault, reason, text",
    [
        ("protective", StopReason.PROTECTIVE_STOP, "protective stop (safety mode 3)"),
        ("emergency", StopReason.EMERGENCY_STOP, "emergency stopped (safety mode 7)"),
        ("disconnect", StopReason.CONNECTION_LOST, "receive connected: False, control connected: False"),
        (
            "runtime_error",
            StopReason.CONNECTION_LOST,
            "getActualQ failed, connection to the robot lost? (RuntimeError: RTDE receive timeout)",
        ),
        ("nan", StopReason.BAD_MEASUREMENT, "non-finite joints"),
    ],
)
def test_faults_at_step_k_stop_and_servo_stop(fault, reason, text):
    ctl, rtde, _, _ = make(faults={5: fault})
    result = ctl.run()
    assert result.reason is reason and result.steps == 5, result.message
    assert text in result.message
    assert len(rtde.calls_to("servoJ")) == 5
    assert rtde.calls_to("servoStop") == [(10.0,)]


def test_servo_stop_failure_after_lost_connection_is_reported_not_raised():
    ctl, rtde, _, _ = make(faults={3: "disconnect"})
    result = ctl.run()
    assert result.reason is StopReason.CONNECTION_LOST
    assert "servoStop failed (RuntimeError" in result.message and "stopScript failed" in result.message
    assert rtde.calls_to("servoStop") == [(10.0,)]  # attempted


def test_script_stopped_from_pendant_and_refused_servoj():
    ctl, rtde, _, _ = make()
    rtde.program_running = False
    result = ctl.run()
    assert result.reason is StopReason.PROGRAM_STOPPED and result.steps == 0 and "not running" in result.message
    ctl, rtde, _, _ = make()
    rtde.servoJ = lambda *args: False
    result = ctl.run()
    assert result.reason is StopReason.PROGRAM_STOPPED and "refused servoJ" in result.message and result.steps == 0
    assert rtde.calls_to("servoStop") == [(10.0,)]


def test_keyboard_interrupt_is_user_interrupt_with_servo_stop():
    ctl, rtde, _, _ = make(StepPolicy(np.full(Q, 0.5), on_call={6: raise_(KeyboardInterrupt())}))
    result = ctl.run()
    assert result.reason is StopReason.USER_INTERRUPT and result.steps == 6 and "Ctrl-C" in result.message
    assert rtde.calls_to("servoStop") == [(10.0,)]


def test_keyboard_interrupt_while_waiting():
    ctl, rtde, _, _ = make()

    def wait(t_start):
        raise KeyboardInterrupt

    rtde.waitPeriod = wait
    result = ctl.run()
    assert result.reason is StopReason.USER_INTERRUPT and result.steps == 1
    assert rtde.calls_to("servoStop") == [(10.0,)]


def test_policy_error_propagates_after_servo_stop():
    ctl, rtde, _, _ = make(StepPolicy(np.full(Q, 0.5), on_call={2: raise_(ZeroDivisionError("bug"))}))
    with pytest.raises(ZeroDivisionError, match="bug"):
        ctl.run()
    assert rtde.calls_to("servoStop") == [(10.0,)]


def test_shape_mismatches_raise_after_servo_stop():
    ctl, rtde, _, _ = make(velocity_limits=(1.0,) * 7)
    with pytest.raises(ValueError, match="getActualQ returned 6 joints but ServoSettings.velocity_limits has 7"):
        ctl.run()
    assert rtde.calls_to("servoStop") == [(10.0,)]
    ctl, rtde, _, _ = make(StepPolicy(np.full(Q, 0.5), on_call={0: lambda a: a[0]}))
    with pytest.raises(ValueError, match=r"policy.act must return a \(1, Q\)"):
        ctl.run()
    assert rtde.calls_to("servoStop") == [(10.0,)]


def test_stop_script_can_be_disabled_and_deceleration_passed():
    ctl, rtde, _, _ = make(max_steps=2, stop_script=False, stop_deceleration=2.5)
    assert ctl.run().reason is StopReason.FINISHED
    assert rtde.calls_to("servoStop") == [(2.5,)] and rtde.calls_to("stopScript") == []


def test_sim_rtde_servoj_steps_and_validates():
    sim = FirstOrderSim(np.zeros(Q), dt=0.002)
    rtde = SimRTDE(sim)
    assert rtde.servoJ([0.1] * Q, 0, 0, 0.008, 0.1, 300) is True
    assert sim.steps == 4 and rtde.time == pytest.approx(0.008)
    np.testing.assert_allclose(rtde.getActualQ(), 0.1 * (1 - 0.5**4))
    assert rtde.initPeriod().total_seconds() == pytest.approx(0.008)
    with pytest.raises(ValueError, match="whole multiple of sim.dt"):
        rtde.servoJ([0.1] * Q, 0, 0, 0.003, 0.1, 300)
    with pytest.raises(ValueError, match="lookahead_time"):
        rtde.servoJ([0.1] * Q, 0, 0, 0.002, 0.01, 300)
    with pytest.raises(ValueError, match="gain"):
        rtde.servoJ([0.1] * Q, 0, 0, 0.002, 0.1, 50)
    with pytest.raises(ValueError, match="6 finite joint positions"):
        rtde.servoJ([0.1] * 5, 0, 0, 0.002, 0.1, 300)
    assert rtde.getSafetyMode() == 1
    rtde.triggerProtectiveStop()
    assert rtde.isProtectiveStopped() and not rtde.isProgramRunning() and rtde.getSafetyMode() == 3
    assert rtde.servoJ([0.5] * Q, 0, 0, 0.002, 0.1, 300) is False and sim.steps == 4  # refused, not moved
    rtde.connected = False
    assert rtde.isConnected() is False
    with pytest.raises(RuntimeError, match="not connected"):
        rtde.getActualQ()


def test_sim_rtde_servo_stop_holds_position():
    sim = FirstOrderSim(np.zeros(Q), dt=0.008)
    rtde = SimRTDE(sim)
    rtde.servoJ([1.0] * Q, 0, 0, 0.008, 0.1, 300)
    rtde.servoStop(5.0)
    np.testing.assert_allclose(sim.target, sim.q())


def test_sim_rtde_uses_only_real_ur_rtde_names():
    rtde_control = pytest.importorskip("rtde_control")
    rtde_receive = pytest.importorskip("rtde_receive")
    real = set(dir(rtde_control.RTDEControlInterface)) | set(dir(rtde_receive.RTDEReceiveInterface))
    ours = {n for n in dir(SimRTDE) if not n.startswith("_") and n[0].islower() and any(c.isupper() for c in n)}
    assert ours and ours <= real, ours - real
    used = {"initPeriod", "waitPeriod", "servoJ", "servoStop", "stopScript", "isConnected", "isProgramRunning", "disconnect"}
    assert used <= set(dir(rtde_control.RTDEControlInterface))
    used = {"getActualQ", "isProtectiveStopped", "isEmergencyStopped", "getSafetyMode", "isConnected"}
    assert used <= set(dir(rtde_receive.RTDEReceiveInterface))


def test_connect_ur_without_ur_rtde(monkeypatch):
    monkeypatch.setitem(sys.modules, "rtde_control", None)  # import -> ImportError
    with pytest.raises(ValueError, match=r"ur-rtde is not installed: pip install 'casf\[ur\]'"):
        connect_ur("192.168.1.10")


def test_connect_ur_opens_both_and_closes_control_on_failure(monkeypatch):
    log = []

    class Control:
        def __init__(self, host):
            self.host = host

        def disconnect(self):
            log.append("control.disconnect")

    class Receive:
        def __init__(self, host):
            if host == "bad":
                raise RuntimeError("timeout")
            self.host = host

    monkeypatch.setitem(sys.modules, "rtde_control", types.SimpleNamespace(RTDEControlInterface=Control))
    monkeypatch.setitem(sys.modules, "rtde_receive", types.SimpleNamespace(RTDEReceiveInterface=Receive))
    control, receive = connect_ur("10.0.0.2")
    assert (control.host, receive.host) == ("10.0.0.2", "10.0.0.2")
    with pytest.raises(ConnectionError, match="receive interface at bad: timeout"):
        connect_ur("bad")
    assert log == ["control.disconnect"]
