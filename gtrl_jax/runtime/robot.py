"""Robot-side helpers around an exported policy: numpy and the standard library only.

- `goal_state(pose, goal_xy, lam)`: the paper's goal state (eqs. 16–18), the numpy twin of the env's.
- `resize_frame(frame, height, width)`: area/bilinear resize of a camera frame to the policy's size.
- `FrameStacker`: keeps the K most recent frames, newest in the last channels; the first frame
  after `reset()` is repeated K times, exactly as the simulator does at episode start (both
  stack through frame_stack.py).
- `RobotLoop`: calls user callables at the policy's training rate (from its metadata), stops at
  each goal of a goal queue, checks every reading before it is used, and sends zero velocity
  when a reading is bad (malformed, non-finite, stale, from the future or older than the one
  before), anything raises, or the policy's command is not finite or outside the export's
  action range, so a robot never keeps driving on an old or a nonsensical command. Each such
  tick is counted per reason (`RobotLoop.faults`, `summary()`).
"""
from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np

from gtrl_jax.runtime import frame_stack


def goal_state(pose, goal_xy, lam: float = 15.0) -> np.ndarray:
    """(d̂, Δφ̂): d̂ = min(‖p − q‖ / λ, 1), Δφ̂ = wrap(atan2(qy − py, qx − px) − ψ) / π ∈ [−1, 1]."""
    pose = np.asarray(pose, dtype=np.float64)
    goal_xy = np.asarray(goal_xy, dtype=np.float64)
    if pose.shape != (3,) or goal_xy.shape != (2,):
        raise ValueError(f"pose must be (x, y, yaw) and goal_xy (x, y); got shapes "
                         f"{pose.shape} and {goal_xy.shape}")
    if not (np.all(np.isfinite(pose)) and np.all(np.isfinite(goal_xy))):
        raise ValueError(f"pose {pose} or goal {goal_xy} is not finite")
    if not lam > 0:
        raise ValueError(f"goal normaliser lam must be > 0, got {lam}")
    dx, dy = goal_xy - pose[:2]
    d = min(math.hypot(dx, dy) / lam, 1.0)
    # Equation 18: one wrap by ±2π (atan2 ∈ [−π, π] and ψ is wrapped first, so one is enough).
    psi_wrapped = (pose[2] + math.pi) % (2 * math.pi) - math.pi
    dphi = math.atan2(dy, dx) - psi_wrapped
    if dphi > math.pi:
        dphi -= 2 * math.pi
    elif dphi < -math.pi:
        dphi += 2 * math.pi
    return np.array([d, dphi / math.pi], dtype=np.float32)


def resize_frame(frame: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize an (h, w, 3) uint8 frame to (height, width, 3): box filter when shrinking by an
    integer factor (a camera's 640×480 → 160×120), bilinear otherwise."""
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"camera frame must be uint8 (h, w, 3), got {frame.dtype} {frame.shape}")
    h, w, _ = frame.shape
    if (h, w) == (height, width):
        return frame
    if h % height == 0 and w % width == 0:
        fy, fx = h // height, w // width
        pooled = frame.reshape(height, fy, width, fx, 3).mean(axis=(1, 3))
        return np.clip(np.rint(pooled), 0, 255).astype(np.uint8)
    # Bilinear with pixel-centre alignment.
    ys = np.clip((np.arange(height) + 0.5) * h / height - 0.5, 0, h - 1)
    xs = np.clip((np.arange(width) + 0.5) * w / width - 0.5, 0, w - 1)
    y0, x0 = np.floor(ys).astype(int), np.floor(xs).astype(int)
    y1, x1 = np.minimum(y0 + 1, h - 1), np.minimum(x0 + 1, w - 1)
    wy, wx = (ys - y0)[:, None, None], (xs - x0)[None, :, None]
    f = frame.astype(np.float32)
    top = f[y0][:, x0] * (1 - wx) + f[y0][:, x1] * wx
    bottom = f[y1][:, x0] * (1 - wx) + f[y1][:, x1] * wx
    return np.clip(np.rint(top * (1 - wy) + bottom * wy), 0, 255).astype(np.uint8)


def to_grey(frame: np.ndarray) -> np.ndarray:
    """ITU-R 601 luma of an (h, w, 3) uint8 frame, as (h, w, 1) uint8."""
    luma = frame.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    return np.clip(np.rint(luma), 0, 255).astype(np.uint8)[..., None]


class FrameStacker:
    """The K most recent frames as one (H, W, C·K) uint8 array, newest frame last."""

    def __init__(self, height: int, width: int, channels: int = 3, frames: int = 4):
        if min(height, width, frames) <= 0 or channels not in (1, 3):
            raise ValueError(f"bad stacker size {height}x{width}, channels={channels} "
                             f"(1 or 3), frames={frames}")
        self.height, self.width, self.channels, self.frames = height, width, channels, frames
        self._stack: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the history: the next frame is repeated K times (as at an episode start)."""
        self._stack = None

    def push(self, frame: np.ndarray) -> np.ndarray:
        """Add a raw RGB camera frame (any size) and return the current stack."""
        frame = resize_frame(frame, self.height, self.width)
        if self.channels == 1:
            frame = to_grey(frame)
        if self._stack is None:
            self._stack = frame_stack.first_stack(frame, self.frames, np)
        else:
            self._stack = frame_stack.push(self._stack, frame, self.channels, np)
        return self._stack

    @property
    def stack(self) -> np.ndarray:
        if self._stack is None:
            raise ValueError("FrameStacker is empty: push a frame first")
        return self._stack


class Fault(RuntimeError):
    """A reading or command `RobotLoop` refuses to act on; `reason` is its key in
    `RobotLoop.faults` (e.g. 'pose_invalid', 'frame_stale', 'bad_command')."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def check_frame(frame) -> np.ndarray:
    """The frame as an array, or Fault('frame_invalid') unless it is uint8 (h, w, 3), h, w ≥ 1."""
    frame = np.asarray(frame)
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3 or min(frame.shape[:2]) < 1:
        raise Fault("frame_invalid", f"camera frame must be uint8 (h, w, 3) with h, w >= 1, "
                                     f"got {frame.dtype} {frame.shape}")
    return frame


def check_pose(pose) -> np.ndarray:
    """The pose as float64 (3,), or Fault('pose_invalid') unless it is three finite numbers."""
    try:
        arr = np.asarray(pose, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != (3,) or not np.isfinite(arr).all():
        raise Fault("pose_invalid", f"pose must be three finite numbers (x, y, yaw), got {pose!r}")
    return arr


def _as_time(x) -> float:
    """x as a float if it is one real number, else NaN (which every time check refuses)."""
    if isinstance(x, (str, bytes, bool)) or np.ndim(x) != 0:
        return math.nan
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


class RobotLoop:
    """Fixed-rate sense → act → command loop that fails safe and stops at its goals.

    get_frame() -> (rgb uint8 (h, w, 3), timestamp_s); get_pose() -> ((x, y, yaw), timestamp_s);
    send_command(v, omega). Timestamps are on `clock`'s time base (default time.monotonic).

    - Rate: the policy's control period from its metadata (the env's dt: the 4-frame stack and
      each command span what they spanned in training). Another `rate_hz` raises ValueError
      unless `override_rate=True` (then the stack spans rate-scaled time: the policy never saw
      that).
    - Goals: `goals` = [(x, y), ...] visited in order (or one `goal_xy`); a goal counts as
      reached within `goal_radius` (default: the training goal radius ξ from the metadata): the
      loop sends zero velocity, records the leg (`legs`: distance driven, time taken), waits
      `pause_s` with zero velocity, restarts the frame stack (as at an episode start) and heads
      for the next goal. After the last goal it only sends zeros (`done` is True).
    - Safety: every reading is checked before it is used: the frame uint8 (h, w, 3) and not
      empty, the pose three finite numbers, each timestamp a finite number, at most
      `future_tolerance_s` ahead of the clock, at most `stale_after_s` old and not older than
      the previous reading of that sensor. A reading that fails, any exception, or a command
      that is not finite or outside the export's action range → `send_command(0, 0)` for that
      tick, the goal stays, the frame stack restarts with the next good frame, the fault is
      counted under its reason (`faults`) and `status` names it; `on_error(exception)` is
      called with the exception (a `Fault`, whose `reason` is the key, or whatever raised).
    - `status`: what the last tick did: 'driving', 'paused', 'goal_reached', 'done' or a fault
      reason; `summary()`: ticks, faults per reason, legs, done.
    """

    def __init__(self, policy, get_frame: Callable, get_pose: Callable, send_command: Callable,
                 goal_xy=None, *, goals=None, rate_hz: float | None = None,
                 override_rate: bool = False, goal_radius: float | None = None,
                 pause_s: float = 1.0, stale_after_s: float = 0.5,
                 future_tolerance_s: float = 0.05,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep, on_error: Callable | None = None):
        meta = policy.meta
        self.period = self.control_period(meta, rate_hz, override_rate)
        if (goal_xy is None) == (goals is None):
            raise ValueError("give exactly one of goal_xy=(x, y) or goals=[(x, y), ...]")
        self.goals = [np.asarray(g, np.float64) for g in ([goal_xy] if goals is None else goals)]
        if not self.goals or any(g.shape != (2,) or not np.isfinite(g).all() for g in self.goals):
            raise ValueError(f"goals must be finite (x, y) points, got {goals or goal_xy}")
        self.goal_radius = float(goal_radius if goal_radius is not None
                                 else meta.get("goal_radius", 0.5))
        if not (self.goal_radius > 0 and stale_after_s > 0 and pause_s >= 0
                and future_tolerance_s >= 0):
            raise ValueError(f"goal_radius ({self.goal_radius}) and stale_after_s "
                             f"({stale_after_s}) must be > 0, pause_s ({pause_s}) and "
                             f"future_tolerance_s ({future_tolerance_s}) >= 0")
        self.policy, self.get_frame, self.get_pose = policy, get_frame, get_pose
        self.send_command, self.stale_after_s, self.pause_s = send_command, stale_after_s, pause_s
        self.future_tolerance_s = future_tolerance_s
        self.clock, self.sleep, self.on_error = clock, sleep, on_error
        self.stacker = FrameStacker(meta["image_height"], meta["image_width"],
                                    meta["channels"], meta["frames"])
        self.lam = meta["goal_lambda"]
        # Commands outside the export's action mapping are refused (with float slack).
        self.v_max = float(meta.get("v_max", math.inf)) * (1 + 1e-6)
        self.omega_max = float(meta.get("omega_max", math.inf)) * (1 + 1e-6)
        self.leg, self.legs = 0, []
        self._leg_start, self._last_xy, self._driven, self._pause_until = None, None, 0.0, None
        self._last_stamp: dict[str, float] = {}   # newest accepted timestamp per sensor
        self.ticks, self.status, self.faults = 0, "not started", {}

    @staticmethod
    def control_period(meta: dict, rate_hz: float | None, override: bool = False) -> float:
        """Seconds per decision: the policy's training control period, checked against rate_hz."""
        trained = meta.get("control_period_s")
        # policy_file.CONTROL_PERIOD_RANGE: `load` refuses others; this guards policy objects
        # that did not come through it (a period of 0 would tick as fast as the CPU allows)
        if trained is not None and not (isinstance(trained, (int, float))
                                        and 1e-3 < trained <= 10.0):
            raise ValueError(f"the policy's control_period_s {trained!r} is not a period in "
                             f"(0.001, 10] s: a damaged policy file?")
        if rate_hz is None:
            if trained is None:
                raise ValueError("this policy file does not record its control period (an "
                                 "older export): pass rate_hz = 1 / the env's dt it was trained "
                                 "with, e.g. rate_hz=5.0 for dt = 0.2 s")
            return float(trained)
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"rate_hz must be a finite number > 0, got {rate_hz}")
        if trained is not None and abs(rate_hz * trained - 1.0) > 1e-3 and not override:
            raise ValueError(f"rate_hz {rate_hz} does not match the policy's training rate "
                             f"{1 / trained:g} Hz (control period {trained} s): its frame stack "
                             f"and commands would span other times than in training; leave "
                             f"rate_hz out, or pass override_rate=True to run it anyway")
        return 1.0 / rate_hz

    @property
    def done(self) -> bool:
        return self.leg >= len(self.goals)

    def summary(self) -> dict:
        """Ticks run, faults per reason (ticks that sent zero velocity for it), the last
        status, the legs driven and whether every goal was reached."""
        return {"ticks": self.ticks, "faults": dict(self.faults), "status": self.status,
                "legs": list(self.legs), "done": self.done}

    def _now(self) -> float:
        now = self.clock()
        if not math.isfinite(_as_time(now)):
            raise Fault("clock_invalid", f"the clock returned {now!r}, not a finite time")
        return _as_time(now)

    def _read(self, name: str, get: Callable, check: Callable, now: float):
        """get() -> (value, timestamp), both checked; Fault('<name>_<why>') if either is bad."""
        reading = get()
        if not (isinstance(reading, (tuple, list)) and len(reading) == 2):
            raise Fault(f"{name}_invalid", f"get_{name}() must return ({name}, timestamp_s), "
                                           f"got {type(reading).__name__}")
        value, raw_stamp = reading
        stamp = _as_time(raw_stamp)
        if not math.isfinite(stamp):
            raise Fault(f"{name}_bad_time", f"{name} timestamp {raw_stamp!r} is not a finite "
                                            f"number")
        if stamp - now > self.future_tolerance_s:
            raise Fault(f"{name}_future", f"{name} timestamp {stamp:.3f} is {stamp - now:.3f} s "
                                          f"ahead of the clock (tolerance "
                                          f"{self.future_tolerance_s} s): clocks out of sync?")
        if now - stamp > self.stale_after_s:
            raise Fault(f"{name}_stale", f"stale input: {name} {now - stamp:.3f} s old "
                                         f"(limit {self.stale_after_s} s)")
        last = self._last_stamp.get(name)
        if last is not None and stamp < last:
            raise Fault(f"{name}_backwards", f"{name} timestamp {stamp:.3f} is older than the "
                                             f"previous {name}'s ({last:.3f})")
        value = check(value)
        self._last_stamp[name] = stamp
        return value

    def _track(self, pose, now) -> bool:
        """Leg bookkeeping for the (checked) pose just read; True when the current goal is
        reached."""
        xy = pose[:2]
        if self._leg_start is None:
            self._leg_start, self._driven = now, 0.0
        elif self._last_xy is not None:
            self._driven += float(np.hypot(*(xy - self._last_xy)))
        self._last_xy = xy
        if not np.hypot(*(self.goals[self.leg] - xy)) <= self.goal_radius:
            return False
        self.legs.append({"goal": self.goals[self.leg].tolist(), "distance_m": self._driven,
                          "time_s": now - self._leg_start})
        self.leg += 1
        self._leg_start, self._pause_until = None, now + self.pause_s
        self.stacker.reset()
        return True

    def _command(self, frame, pose) -> tuple[float, float]:
        """The policy's (v, ω) for a checked frame and pose; Fault('bad_command') unless it is
        finite and inside the export's action range."""
        stack = self.stacker.push(frame)
        goal = goal_state(pose, self.goals[self.leg], self.lam)
        v, omega = (float(c) for c in self.policy.act(stack, goal))
        if not (0.0 <= v <= self.v_max and abs(omega) <= self.omega_max):  # NaN fails too
            raise Fault("bad_command", f"policy command (v={v}, omega={omega}) is not finite "
                                       f"or outside [0, {self.v_max}] x ±{self.omega_max}")
        return v, omega

    def tick(self) -> tuple[float, float]:
        """One decision; returns the (v, ω) that was sent."""
        v, omega, stage, error = 0.0, 0.0, "clock", None
        try:
            now = self._now()
            if self.done:
                status = "done"
            elif self._pause_until is not None and now < self._pause_until:
                status = "paused"
            else:
                self._pause_until = None
                stage = "frame"
                frame = self._read("frame", self.get_frame, check_frame, now)
                stage = "pose"
                pose = self._read("pose", self.get_pose, check_pose, now)
                if self._track(pose, now):
                    status = "goal_reached"
                else:
                    stage = "policy"
                    v, omega = self._command(frame, pose)
                    status = "driving"
        except Exception as e:  # noqa: BLE001 — any failure must stop the robot
            v, omega, error = 0.0, 0.0, e
            status = e.reason if isinstance(e, Fault) else f"{stage}_error"
            self.faults[status] = self.faults.get(status, 0) + 1
            # the stack would span the outage: restart it, as at an episode start
            self.stacker.reset()
        self.status, self.ticks = status, self.ticks + 1
        self.send_command(v, omega)
        if error is not None and self.on_error is not None:   # after the stop is sent
            self.on_error(error)
        return v, omega

    def run(self, max_ticks: int | None = None) -> None:
        """Tick at the fixed rate until every goal is reached or max_ticks (None = no limit);
        zero velocity on exit."""
        n = 0
        try:
            while (max_ticks is None or n < max_ticks) and not self.done:
                start = _as_time(self.clock())
                self.tick()
                n += 1
                wait = self.period - (_as_time(self.clock()) - start)
                # a clock that returns NaN must not turn the loop into a busy loop
                self.sleep(min(max(wait, 0.0), self.period) if math.isfinite(wait) else self.period)
        finally:
            self.send_command(0.0, 0.0)
