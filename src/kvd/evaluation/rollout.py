"""Test-mode rollouts: run a policy for one episode on a recorded platform, keep the step infos."""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kvd.atomic import write_json
from kvd.platform import MotionReport, Platform, PlatformWrapper

# ----------------------------------------------------------------------------- JSON helpers


def to_jsonable(value: Any) -> Any:
    """NumPy arrays and scalars, tuples and nested dicts -> plain JSON types (NaN -> None)."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if math.isfinite(v) else None  # JSON has no NaN/inf
    if value is None or isinstance(value, str):
        return value
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_jsonable(dataclasses.asdict(value))
    return repr(value)


# ----------------------------------------------------------------------------- platform tap


class PlatformTap(PlatformWrapper):
    """A pass-through :class:`Platform` that keeps the last frame and times the platform calls.

    The env captures frames internally; recording or showing them must not capture twice (on
    the sim that would draw extra sensor noise and change the episode). The wall time spent
    in ``reset``/``move``/``capture`` is accumulated so the rest of a step (perception,
    planning, encoding) can be told apart from robot and camera time. Attributes of the
    wrapped platform (``phantom``, ``ground_truth``, ``config`` ...) are forwarded
    (:class:`kvd.platform.PlatformWrapper`).

    Args:
        inner: The platform to wrap.
    """

    def __init__(self, inner: Platform) -> None:
        super().__init__(inner)
        self.last_frame: np.ndarray | None = None
        self._elapsed_ms = 0.0

    def pop_elapsed_ms(self) -> float:
        """Wall time spent in the wrapped platform since the last call, ms."""
        out, self._elapsed_ms = self._elapsed_ms, 0.0
        return out

    def _timed(self, func: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return func(*args, **kwargs)
        finally:
            self._elapsed_ms += 1000.0 * (time.perf_counter() - t0)

    def reset(self, seed: int | None = None, *, rotation_deg: float = 0.0) -> None:
        self._timed(self.inner.reset, seed, rotation_deg=rotation_deg)

    def capture(self) -> np.ndarray:
        frame = self._timed(self.inner.capture)
        self.last_frame = frame
        return frame

    def move(self, translation_mm: float, rotation_deg: float) -> MotionReport:
        return self._timed(self.inner.move, translation_mm, rotation_deg)


def find_tap(env: Any) -> PlatformTap | None:
    """The :class:`PlatformTap` an env (or any wrapper of it) drives, if any."""
    platform = getattr(getattr(env, "unwrapped", env), "platform", None)
    return platform if isinstance(platform, PlatformTap) else None


# ----------------------------------------------------------------------------- rollout


@dataclass
class StepEvent:
    """What ``on_step`` gets after every env step.

    Attributes:
        step: 1-based step index.
        action: The policy's action (env action space, [-1, 1]^2).
        reward: Step reward.
        terminated: Success or out of range.
        truncated: Step limit.
        info: The env's step info.
        record: The JSON-ready record stored in the trajectory for this step.
        frame: The camera frame the step ended on (needs a :class:`PlatformTap`), else None.
        trajectory: The trajectory so far (to save a partial one if the episode fails later).
    """

    step: int
    action: np.ndarray
    reward: float
    terminated: bool
    truncated: bool
    info: dict[str, Any]
    record: dict[str, Any]
    frame: np.ndarray | None = None
    trajectory: Trajectory | None = None


@dataclass
class Trajectory:
    """One recorded episode: the reset info and one record (the step info plus action,
    reward and timings) per step, all JSON-ready.

    Attributes:
        reset_info: Info of ``env.reset`` with ``reset_ms`` (wall time) and, with a tap,
            ``platform_ms`` and ``compute_ms`` (segmentation, detection, planning).
        steps: Step records: the step info, ``action``, ``reward``, ``terminated``,
            ``truncated``, ``policy_ms``, ``step_ms`` and, with a tap, ``platform_ms``,
            ``compute_ms``.
        meta: Free-form description (policy, platform, target ...).
    """

    reset_info: dict[str, Any]
    steps: list[dict[str, Any]] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        return len(self.steps)

    @property
    def success(self) -> bool:
        """Whether the last step reached the target."""
        return bool(self.steps and self.steps[-1].get("is_success", False))

    @property
    def total_reward(self) -> float:
        return float(sum(s.get("reward", 0.0) for s in self.steps))

    def _sum(self, key: str) -> float:
        return float(sum(s.get(key) or 0.0 for s in self.steps))

    def summary(self) -> dict[str, Any]:
        """Episode figures: success, steps, reward, movement and procedure time.

        Procedure time is the robot's motor time (T_P + T_R of every executed move) plus the
        computing time of the loop: segmentation and planning at reset, tip detection,
        observation and policy per step. Without a :class:`PlatformTap` the robot and camera
        wall time cannot be split off, so the compute part is then the whole reset and step
        wall time plus the policy time (an upper bound).
        """
        motor_ms = self._sum("motor_time_ms")
        policy_ms = self._sum("policy_ms")
        if "compute_ms" in self.reset_info:
            compute_ms = float(self.reset_info["compute_ms"]) + self._sum("compute_ms") + policy_ms
        else:
            compute_ms = float(self.reset_info.get("reset_ms", 0.0)) + self._sum("step_ms")
            compute_ms += policy_ms
        last = self.steps[-1] if self.steps else self.reset_info
        return {
            "success": self.success,
            "steps": self.n_steps,
            "total_reward": self.total_reward,
            "terminated": bool(self.steps and self.steps[-1].get("terminated", False)),
            "truncated": bool(self.steps and self.steps[-1].get("truncated", False)),
            "out_of_range": bool(self.steps and self.steps[-1].get("out_of_range", False)),
            "final_distance_to_target_px": last.get("distance_to_target_px"),
            "final_distance_to_target_mm": last.get("distance_to_target_mm"),
            "translation_travel_mm": float(
                sum(abs(s.get("translation_mm") or 0.0) for s in self.steps)
            ),
            "rotation_travel_deg": float(
                sum(abs(s.get("rotation_deg") or 0.0) for s in self.steps)
            ),
            "net_translation_mm": self._sum("translation_mm"),
            "motor_time_ms": motor_ms,
            "policy_ms": policy_ms,
            "compute_ms": compute_ms,
            "procedure_time_s": (motor_ms + compute_ms) / 1000.0,
        }

    def to_dict(self) -> dict[str, Any]:
        return to_jsonable(
            {
                "meta": self.meta,
                "summary": self.summary(),
                "reset": self.reset_info,
                "steps": self.steps,
            }
        )

    def save(self, path: str | Path) -> Path:
        """Write the trajectory (with its summary) as JSON."""
        return write_json(path, self.to_dict(), indent=1)

    @classmethod
    def load(cls, path: str | Path) -> Trajectory:
        """Read a trajectory written by :meth:`save` (the summary is recomputed)."""
        d = json.loads(Path(path).read_text(encoding="utf-8"))
        return cls(reset_info=d["reset"], steps=d["steps"], meta=d.get("meta", {}))


# An SB3 model (anything with ``predict(obs, deterministic=...)``) or an ``obs -> action`` callable.
Policy = Any


def policy_action(policy: Policy, obs: Any, deterministic: bool = True) -> np.ndarray:
    """The action of an SB3 model (``predict``) or of a plain ``obs -> action`` callable."""
    if hasattr(policy, "predict"):
        action, _ = policy.predict(obs, deterministic=deterministic)
    else:
        action = policy(obs)
    return np.asarray(action, dtype=np.float32).reshape(-1)


def start_episode(
    env: Any,
    *,
    seed: int | None = None,
    meta: dict[str, Any] | None = None,
    options: dict[str, Any] | None = None,
) -> tuple[Any, Trajectory]:
    """Reset ``env`` and start the recorded trajectory of the episode (what
    :func:`run_episode` does before the first action; for loops that pick actions
    themselves, such as the operator console).

    Returns:
        ``(observation, trajectory)``: the trajectory holds the reset info with ``reset_ms``
        and, with a :class:`PlatformTap`, ``platform_ms`` and ``compute_ms``.
    """
    tap = find_tap(env)
    if tap is not None:
        tap.pop_elapsed_ms()
    t0 = time.perf_counter()
    obs, info = env.reset(seed=seed, options=options)
    reset_ms = 1000.0 * (time.perf_counter() - t0)
    reset_info = to_jsonable(info)
    reset_info["reset_ms"] = reset_ms
    if tap is not None:
        platform_ms = tap.pop_elapsed_ms()
        reset_info.update(platform_ms=platform_ms, compute_ms=max(reset_ms - platform_ms, 0.0))
    return obs, Trajectory(reset_info=reset_info, meta=dict(meta or {}))


def record_step(
    traj: Trajectory,
    env: Any,
    action: np.ndarray,
    reward: float,
    terminated: bool,
    truncated: bool,
    info: dict[str, Any],
    policy_ms: float,
    step_s: float,
) -> dict[str, Any]:
    """Append one step's record (the step info plus action, reward and timings) to ``traj``.

    Args:
        traj: The episode's trajectory (from :func:`start_episode`).
        env: The env stepped (its :class:`PlatformTap`, if any, splits platform from compute).
        action: The action taken (env action space).
        reward: Step reward.
        terminated: Step result.
        truncated: Step result.
        info: The env's step info.
        policy_ms: Time the policy took to choose the action (0 for an operator).
        step_s: Wall time of ``env.step``, s.

    Returns:
        The JSON-ready record appended.
    """
    record = to_jsonable(info)
    record.update(
        step=traj.n_steps + 1,
        action=to_jsonable(np.asarray(action, dtype=np.float32).reshape(-1)),
        reward=float(reward),
        terminated=bool(terminated),
        truncated=bool(truncated),
        policy_ms=float(policy_ms),
        step_ms=1000.0 * step_s,
    )
    tap = find_tap(env)
    if tap is not None:
        platform_ms = tap.pop_elapsed_ms()
        record.update(platform_ms=platform_ms, compute_ms=max(record["step_ms"] - platform_ms, 0.0))
    traj.steps.append(record)
    return record


def run_episode(
    env: Any,
    policy: Policy,
    *,
    deterministic: bool = True,
    on_step: Callable[[StepEvent], None] | None = None,
    on_reset: Callable[[Trajectory, np.ndarray | None], None] | None = None,
    seed: int | None = None,
    max_steps: int | None = None,
    meta: dict[str, Any] | None = None,
    options: dict[str, Any] | None = None,
) -> Trajectory:
    """Run ``policy`` on ``env`` for one episode (test mode) and record every step.

    Args:
        env: A gymnasium env (e.g. the nav env, possibly wrapped by the encoder wrapper).
        policy: An SB3 model (``predict(obs, deterministic=...)``) or ``obs -> action``.
        deterministic: Use the policy's mean action (SAC test mode).
        on_step: Called after every step (progress lines, frames, live view).
        on_reset: Called after the reset, before the first action, with the (empty)
            trajectory and the first frame (with a tap); raising here aborts before anything
            moves (e.g. a pre-flight check of the detected start tip).
        seed: Reset seed.
        max_steps: Stop after this many steps even if the env has not ended (None: the env's).
        meta: Stored in the trajectory.
        options: Reset options (the nav env takes ``{"target": "LCA"}``).

    Returns:
        The trajectory; if ``on_step`` or the env raises, the exception propagates (callers
        that must clean up, e.g. retract the wire, do so in ``finally``).
    """
    obs, traj = start_episode(env, seed=seed, meta=meta, options=options)
    tap = find_tap(env)
    if on_reset is not None:
        on_reset(traj, None if tap is None else tap.last_frame)
    step = 0
    while max_steps is None or step < max_steps:
        t0 = time.perf_counter()
        action = policy_action(policy, obs, deterministic)
        t1 = time.perf_counter()
        obs, reward, terminated, truncated, info = env.step(action)
        t2 = time.perf_counter()
        step += 1
        record = record_step(
            traj, env, action, reward, terminated, truncated, info, 1000.0 * (t1 - t0), t2 - t1
        )
        if on_step is not None:
            frame = None if tap is None else tap.last_frame
            event = StepEvent(
                step, action, float(reward), terminated, truncated, info, record, frame, traj
            )
            on_step(event)
        if terminated or truncated:
            break
    return traj


# ----------------------------------------------------------------------------- retraction


@dataclass(frozen=True)
class Retraction:
    """What :func:`retract` did.

    Attributes:
        moves: Moves sent.
        translation_mm: Total executed translation (negative: pulled back).
        motor_time_ms: Motor time of those moves.
        remaining_mm: Accumulated translation left afterwards (0 when back at the start).
        message: Why it stopped early, empty when it completed.
        interrupted: A STOP ended it (the last move's report said so).
    """

    moves: int
    translation_mm: float
    motor_time_ms: float
    remaining_mm: float
    message: str = ""
    interrupted: bool = False

    @property
    def complete(self) -> bool:
        return abs(self.remaining_mm) < 1e-3 and not self.message


def retract(platform: Platform, max_step_mm: float, *, max_moves: int = 1000) -> Retraction:
    """Pull (or push) the wire back to the start of the movement range, in steps of at most
    ``max_step_mm``, with no rotation, through the platform's own safety checks.

    Never raises for a platform refusal, a move that executes nothing or a STOP (a move
    whose report says ``interrupted``): it stops there and says so in ``message`` (the caller
    decides what to tell the operator); nothing is sent after a STOP. Hardware errors
    propagate.
    """
    if not (math.isfinite(max_step_mm) and max_step_mm > 0):
        raise ValueError(f"retract: max_step_mm must be > 0, got {max_step_mm!r}")
    moves, total, motor_ms, message, interrupted = 0, 0.0, 0.0, "", False
    while abs(platform.accumulated_translation_mm) > 1e-6 and moves < max_moves:
        remaining = platform.accumulated_translation_mm
        step = -math.copysign(min(max_step_mm, abs(remaining)), remaining)
        report = platform.move(step, 0.0)
        moves += 1
        total += report.translation_mm
        motor_ms += report.motor_time_ms
        if report.interrupted:
            interrupted = True
            message = f"stopped by STOP ({report.message})" if report.message else "stopped by STOP"
            break
        if report.refused or abs(report.translation_mm) < 1e-9:
            message = report.message or "the platform executed no translation"
            break
    if not message and moves >= max_moves and abs(platform.accumulated_translation_mm) > 1e-6:
        message = f"gave up after {max_moves} moves"
    remaining_mm = float(platform.accumulated_translation_mm)
    return Retraction(moves, total, motor_ms, remaining_mm, message, interrupted)
