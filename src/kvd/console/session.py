"""The console session: one worker thread that owns the platform, runs trials and feeds the view.

Everything that moves the wire happens in the worker thread, one move at a time, through
the nav env (:class:`kvd.envs.GuidewireNavEnv`) over a :class:`StoppablePlatform`:

- an operator increment (held key or stick, or one ``move`` from the page's API) is one env
  step with the action ``(translation / S, rotation / R)``; one that would leave the
  movement range is handed to the platform's guard, which refuses it, and the page is told;
- an autonomous trial runs the policy in test mode as ``kvd run`` does (Algorithm 1: the
  same env, encoder and deterministic actions, :func:`kvd.evaluation.start_episode` /
  :func:`kvd.evaluation.record_step`), one step per loop, so a take-over or a STOP lands
  between two steps, or inside one at the next chunk of the move.

STOP (:meth:`ConsoleSession.stop`) may come from any thread: it cuts the move in progress
at its next chunk, drops held input, fails every command still queued, and ends the trial,
which is saved (JSON, and one Minari episode). A retraction in progress ends too, and nothing
moves until the operator's next command. Served by the web app, the session takes commands
only from the one control link (:meth:`ConsoleSession.attach_control`): each queued command
carries the link that sent it and is dropped when that link is gone, and start, move and
retract are refused while no page controls. Any error while moving stops the motors and puts
the session in a fault state that refuses further motion (restart the console after checking
the bench), as ``kvd run`` stops on every error.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from kvd import atomic
from kvd.config import EnvConfig, to_dict
from kvd.config.migrate import flat_overrides
from kvd.console.config import ConsoleConfig, ConsoleError, PolicyChoice
from kvd.console.demos import env_name
from kvd.console.motion import StoppablePlatform
from kvd.console.trials import trial_path
from kvd.console.view import ViewFrame, mask_contours
from kvd.constants import TARGETS
from kvd.envs import GuidewireNavEnv
from kvd.evaluation.rollout import (
    PlatformTap,
    Trajectory,
    policy_action,
    record_step,
    retract,
    start_episode,
    to_jsonable,
)
from kvd.platform import Platform


class _NavRecorder(gym.Wrapper):
    """Keeps the nav env's own observation and info (below any encoder) for the demonstrations."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.last_obs: Any = None
        self.last_info: dict[str, Any] = {}

    def reset(self, **kwargs: Any) -> Any:
        obs, info = self.env.reset(**kwargs)
        self.last_obs, self.last_info = obs, info
        return obs, info

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.last_obs, self.last_info = obs, info
        return obs, reward, terminated, truncated, info


def _recorder(env: Any) -> _NavRecorder:
    e = env
    while not isinstance(e, _NavRecorder):
        e = getattr(e, "env", None)
        if e is None:
            raise TypeError("the trial env has no _NavRecorder around its nav env")
    return e


@dataclass
class _Jog:
    """Held operator input: the last axes the page sent and the press they belong to."""

    push: float = 0.0
    rotate: float = 0.0
    speed: float = 0.5
    press: int = 0
    press_t: float = 0.0
    last_t: float = 0.0
    pending: tuple[float, float, float, int] | None = None  # a press not yet executed


@dataclass
class _Trial:
    number: int
    mode: str  # "manual" | "autonomous" (becomes "takeover" when the operator takes over)
    target: str
    policy: str | None
    seed: int
    env: Any
    policy_obj: Any
    traj: Trajectory
    obs: Any
    started_wall: float
    started_at: str
    episode: Any  # demos.EpisodeRecord or None
    trail: deque = field(default_factory=deque)
    motor_ms: float = 0.0
    takeover_step: int | None = None
    wall_s: float = 0.0
    active: bool = True
    end_reason: str = ""
    last_info: dict[str, Any] = field(default_factory=dict)


#: ``(target, env config) -> env settings`` of a trial: flat field names (``tip_source=...``) or
#: sections (``task={...}``), as :func:`kvd.config.migrate.flat_overrides` reads them.
EnvOverrides = Callable[[str, EnvConfig], dict[str, Any]]


@dataclass(frozen=True)
class _Command:
    """A queued command: what, for whom, and the STOP count and control link it was sent under."""

    name: str
    args: tuple
    future: Future
    stops: int
    link: int | None


class ConsoleSession:
    """The console's state and its worker thread (see the module docstring).

    Args:
        platform: The sim or bench platform (the session closes it).
        out_dir: The session folder (trials, demonstrations).
        manual_env: The nav env config of manual trials (its target and step limit are set
            per trial).
        env_overrides: ``(target, env config) -> env settings`` of a trial's env
            (:data:`EnvOverrides`: tip source, segmenter weights, the bench's target pixel and
            range); may raise ``ValueError`` to refuse the target.
        policies: The policies the page offers.
        config: Console behaviour.
        demos: A :class:`kvd.console.demos.DemonstrationWriter`, or None to record none.
        info: Shown on the page and written to ``session.json`` (platform, phantom ...).
        start_check: Called with each trial's reset info before anything moves (the bench's
            start-tip check); raising refuses the trial.
        targets_px: Target pixels shown before a trial (the phantom's or the bench config's).
        limits: The platform's own per-step limits and movement range (default: the manual
            env's, which should be the same).
    """

    def __init__(
        self,
        platform: Platform,
        out_dir: str | Path,
        *,
        manual_env: EnvConfig | None = None,
        env_overrides: EnvOverrides | None = None,
        policies: list[PolicyChoice] | None = None,
        config: ConsoleConfig | None = None,
        demos: Any = None,
        info: dict[str, Any] | None = None,
        start_check: Callable[[dict[str, Any]], None] | None = None,
        targets_px: dict[str, tuple[float, float]] | None = None,
        limits: Any = None,
    ) -> None:
        self.config = config or ConsoleConfig()
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.manual_env = manual_env or EnvConfig()
        self.env_overrides = env_overrides or (lambda target, cfg: {})
        self.policies = {p.name: p for p in (policies or [])}
        self.demos = demos
        self.info = dict(info or {})
        self.start_check = start_check
        self.targets_px = {k: tuple(map(float, v)) for k, v in (targets_px or {}).items()}
        self.interrupt = threading.Event()
        self.inner = platform
        self.platform = StoppablePlatform(
            platform,
            limits or self.manual_env.task.limits,
            self.config.chunk,
            interrupt=self.interrupt,
            on_chunk=self._on_chunk,
        )
        self.tap = PlatformTap(self.platform)
        self._envs: dict[tuple[str, str], Any] = {}
        self._loaded: dict[str, Any] = {}
        self._lock = threading.RLock()
        self._wake = threading.Condition(self._lock)
        self._commands: deque[_Command] = deque()  # guarded by _lock
        self._stops = 0  # STOPs so far: a command queued before the last one is not run
        self.control_required = False  # set by the web app: commands need the control link
        self._control_link: int | None = None
        self._links = 0
        self._jog = _Jog(speed=self.config.default_speed)
        self._trial: _Trial | None = None
        self._trials_done = 0
        self._stop_reason: str | None = None
        self._listeners: list[Callable[[], None]] = []
        self._fault: str | None = None
        self._busy: str | None = None
        self._events: deque[dict[str, Any]] = deque(maxlen=50)
        self._event_id = 0
        self._moves = 0
        self._last_press = 0
        self._last_step: dict[str, Any] | None = None
        self._last_report: dict[str, Any] | None = None
        self._version = 0
        self._view = ViewFrame(seq=0, frame=np.zeros((16, 16), np.uint8))
        self._view_t = 0.0
        self._contours: tuple[int, tuple[np.ndarray, ...]] = (0, ())
        self._selected_target = TARGETS[0]
        self._odometry0: float | None = None
        self._closing = threading.Event()
        self._write_session_file()
        self._publish(self._capture())
        self._thread = threading.Thread(target=self._loop, name="kvd-console", daemon=True)
        self._thread.start()

    # ================================================================== commands (any thread)
    def start_trial(
        self, mode: str, target: str, policy: str | None = None, *, link: int | None = None
    ) -> Future:
        """Queue a new trial: ``mode`` manual or autonomous (with ``policy``), for ``target``.
        ``link``: the control link that asks (:meth:`attach_control`; needed when
        :attr:`control_required`).

        Raises:
            ConsoleError: Unknown mode, target or policy, a fault, or no control link.
        """
        self._check_link(link)
        if mode not in ("manual", "autonomous"):
            raise ConsoleError(f"mode must be 'manual' or 'autonomous', got {mode!r}")
        if target not in TARGETS:
            raise ConsoleError(f"target must be one of {TARGETS}, got {target!r}")
        if mode == "autonomous":
            if not self.policies:
                raise ConsoleError("no policy to run: start the console with --policy")
            if policy not in self.policies:
                raise ConsoleError(
                    f"unknown policy {policy!r}: choose one of {sorted(self.policies)}"
                )
        self._check_fault()
        policy = policy if mode == "autonomous" else None
        return self._queue("start", mode, target, policy, link=link)

    def select_target(self, target: str) -> None:
        """Show ``target`` on the view before a trial starts."""
        if target not in TARGETS:
            raise ConsoleError(f"target must be one of {TARGETS}, got {target!r}")
        with self._lock:
            self._selected_target = target
            self._changed()

    def jog(
        self, push: float, rotate: float, speed: float, press: int, *, link: int | None = None
    ) -> None:
        """Held operator input: axes in [-1, 1] (+push: insert, +rotate: counter-clockwise),
        ``speed`` in (0, 1], ``press`` a number that changes with every new press. The page
        repeats it while the input is held; all zero releases it."""
        self._check_link(link)
        values = (push, rotate, speed)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
            raise ConsoleError(f"jog values must be finite numbers, got {values!r}")
        push, rotate = float(np.clip(push, -1, 1)), float(np.clip(rotate, -1, 1))
        speed = float(np.clip(speed, 0.05, 1.0))
        now = time.monotonic()
        with self._lock:
            j = self._jog
            j.speed = speed
            if push == 0.0 and rotate == 0.0:
                j.push = j.rotate = 0.0
                return
            if press != j.press:
                j.press, j.press_t = press, now
                j.pending = (push, rotate, speed, press)
            j.push, j.rotate, j.last_t = push, rotate, now
            self._wake.notify_all()

    def move(
        self, translation_mm: float, rotation_deg: float, *, link: int | None = None
    ) -> Future:
        """One operator move (the page's API; the scripted controller uses it): executed as one
        env step through the same guard as the increments. The future gives its report
        (``interrupted`` when a STOP cut it)."""
        self._check_link(link)
        values = (translation_mm, rotation_deg)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
            raise ConsoleError(f"move needs finite numbers, got {values!r}")
        self._check_fault()
        return self._queue("move", float(translation_mm), float(rotation_deg), link=link)

    def take_over(self, *, link: int | None = None) -> Future:
        """The operator takes over the running autonomous trial (it goes on as manual)."""
        self._check_link(link)
        with self._lock:
            t = self._trial
            if t is None or not t.active or t.mode != "autonomous":
                raise ConsoleError("no autonomous trial is running")
            self.interrupt.set()  # the policy's move in progress ends at its next chunk
        return self._queue("takeover", link=link)

    def retract(self, *, link: int | None = None) -> Future:
        """Pull the wire back to the start of the movement range (no trial may be running)."""
        self._check_link(link)
        self._check_fault()
        return self._queue("retract", link=link)

    def stop(self, reason: str = "STOP") -> None:
        """Stop now: cut the move in progress (a retraction included), drop held input, fail
        every queued command, end the running trial; nothing moves until the next command."""
        with self._lock:
            self._stops += 1
            self.interrupt.set()
            self._jog.push = self._jog.rotate = 0.0
            self._jog.pending = None
            if self._stop_reason is None:
                self._stop_reason = reason
            self._wake.notify_all()
            running = self._trial is not None and self._trial.active
            queued = list(self._commands)
            self._commands.clear()
        dropped = sum(_fail(cmd.future, f"cancelled by {reason}") for cmd in queued)
        if running or self._busy or dropped:
            more = f"; {dropped} queued command(s) cancelled" if dropped else ""
            self._event("warning", f"{reason}: stopping{more}")

    def attach_control(self) -> int:
        """A control link (the page that drives) connected: returns its number, which its
        commands carry. From the first one on, commands without the current link are
        refused (:attr:`control_required`)."""
        with self._lock:
            self._links += 1
            self._control_link = self._links
            self.control_required = True
            self._changed()
            return self._links

    def detach_control(self, link: int, reason: str) -> None:
        """The control link ``link`` is gone (closed, dropped, dead-man): STOP with ``reason``;
        its queued commands are cancelled and nothing it sent runs any more."""
        with self._lock:
            if self._control_link == link:
                self._control_link = None
            self._changed()
        self.stop(reason)

    @property
    def controlled(self) -> bool:
        """Whether a control link is connected."""
        return self._control_link is not None

    def close(self) -> None:
        """Stop, save the running trial, retract the wire and release the platform."""
        if self._closing.is_set():
            return
        self.stop("console closing")
        fut = self._queue("close")
        try:
            fut.result(timeout=120)
        except Exception as exc:  # the worker reports, closing goes on
            self._event("error", f"closing: {exc}")
        self._closing.set()
        with self._lock:
            self._wake.notify_all()
        self._thread.join(timeout=10)
        for env in self._envs.values():
            try:
                env.close()
            except Exception:
                pass
        self.platform.close()

    # ================================================================== views (any thread)
    def latest_view(self) -> ViewFrame:
        with self._lock:
            return self._view

    def add_listener(self, callback: Callable[[], None]) -> Callable[[], None]:
        """Call ``callback`` (from the worker thread) whenever the state changes; returns a
        function that removes it."""
        with self._lock:
            self._listeners.append(callback)

        def remove() -> None:
            with self._lock:
                if callback in self._listeners:
                    self._listeners.remove(callback)

        return remove

    @property
    def version(self) -> int:
        """Increases whenever the state changes (the page refreshes its readouts)."""
        return self._version

    def state(self) -> dict[str, Any]:
        """Everything the page shows, JSON-ready."""
        with self._lock:
            t = self._trial
            trial = None
            readouts: dict[str, Any] = {
                "inserted_mm": self.inner.accumulated_translation_mm,
                "rotation_deg": self.platform.rotation_deg,
                "distance_to_target_mm": None,
                "distance_to_target_px": None,
                "elapsed_s": None,
                "motor_s": None,
                "tip_detected": None,
            }
            if t is not None:
                elapsed = time.perf_counter() - t.started_wall if t.active else t.wall_s
                readouts.update(
                    distance_to_target_mm=t.last_info.get("distance_to_target_mm"),
                    distance_to_target_px=t.last_info.get("distance_to_target_px"),
                    elapsed_s=elapsed,
                    motor_s=t.motor_ms / 1000.0,
                    tip_detected=t.last_info.get("tip_detected"),
                )
                trial = {
                    "number": t.number,
                    "mode": t.mode,
                    "target": t.target,
                    "policy": t.policy,
                    "active": t.active,
                    "steps": t.traj.n_steps,
                    "reached": bool(t.traj.success),
                    "end_reason": t.end_reason,
                    "takeover_step": t.takeover_step,
                }
            cfg = self.config
            return to_jsonable(
                {
                    "type": "state",
                    "version": self._version,
                    "info": self.info,
                    "session": self.out_dir.name,
                    "out_dir": str(self.out_dir),
                    "targets": list(TARGETS),
                    "selected_target": self._selected_target,
                    "policies": sorted(self.policies),
                    "jog": {
                        "translation_mm": cfg.jog_translation_mm,
                        "rotation_deg": cfg.jog_rotation_deg,
                        "speed": self._jog.speed,
                        "default_speed": cfg.default_speed,
                        "repeat_delay_s": cfg.repeat_delay_s,
                    },
                    "trial": trial,
                    "trials_done": self._trials_done,
                    "readouts": readouts,
                    "last_step": self._last_step,
                    "moves": self._moves,
                    "last_press": self._last_press,
                    "busy": self._busy,
                    "fault": self._fault,
                    "controlled": self._control_link is not None,
                    "events": list(self._events)[-20:],
                    "frame_seq": self._view.seq,
                }
            )

    # ================================================================== internals
    def _queue(self, name: str, *args: Any, link: int | None = None) -> Future:
        fut: Future = Future()
        with self._lock:
            self._commands.append(_Command(name, args, fut, self._stops, link))
            self._wake.notify_all()
        return fut

    def _check_link(self, link: int | None) -> None:
        if not self.control_required:
            return  # no web app: the caller (a script, a test) is the operator
        if self._control_link is None:
            raise ConsoleError("no page controls the console: open the control link first")
        if link != self._control_link:
            raise ConsoleError("this command does not come from the controlling page")

    def _check_fault(self) -> None:
        if self._fault is not None:
            raise ConsoleError(f"the console is in a fault state ({self._fault}): restart it")

    def _changed(self) -> None:
        self._version += 1
        for callback in list(self._listeners):
            try:
                callback()
            except Exception:  # a closed page's loop: it removes itself soon
                pass

    def _event(self, level: str, text: str) -> None:
        with self._lock:
            self._event_id += 1
            self._events.append(
                {"id": self._event_id, "level": level, "text": text, "t": time.time()}
            )
            self._changed()

    def _write_session_file(self) -> None:
        data = {
            "session": self.out_dir.name,
            "started_at": _dt.datetime.now().isoformat(timespec="seconds"),
            "info": self.info,
            "config": dataclasses.asdict(self.config),
            "manual_env": to_dict(self.manual_env),
            "policies": {
                n: {k: str(v) for k, v in p.paths.items()} for n, p in self.policies.items()
            },
        }
        atomic.write_json(self.out_dir / "session.json", to_jsonable(data))

    # ------------------------------------------------------------------ the worker
    def _loop(self) -> None:
        while not self._closing.is_set():
            try:
                if self._step_once():
                    continue
            except Exception as exc:  # a fault: stop everything, keep serving the page
                self._set_fault(exc)
            with self._lock:
                if not self._commands and self._stop_reason is None:
                    self._wake.wait(timeout=self._idle_wait_s())
            if self._live_due():
                try:
                    self._publish(self._capture())
                except Exception as exc:
                    self._set_fault(exc)

    def _idle_wait_s(self) -> float:
        fps = self.config.live_fps
        j = self._jog
        if j.push or j.rotate:
            return 0.02  # held input: look again soon (repeat delay, hold timeout)
        return 0.25 if fps <= 0 else max(0.005, 1.0 / fps - (time.monotonic() - self._view_t))

    def _live_due(self) -> bool:
        fps = self.config.live_fps
        return fps > 0 and time.monotonic() - self._view_t >= 1.0 / fps

    def _step_once(self) -> bool:
        """Do the next thing there is to do; False when idle."""
        if self._stop_reason is not None:
            self._handle_stop()
            return True
        with self._lock:
            cmd = self._commands.popleft() if self._commands else None
        if cmd is not None:
            self._run_command(cmd)
            return True
        t = self._trial
        if t is not None and t.active and t.mode == "autonomous":
            self._policy_step(t)
            return True
        inc = self._next_increment()
        if inc is not None:
            push, rotate, speed, press = inc
            cfg = self.config
            try:
                report = self._operator_step(
                    push * speed * cfg.jog_translation_mm,
                    rotate * speed * cfg.jog_rotation_deg,
                    press=press,
                )
            except ConsoleError as exc:
                self._event("warning", str(exc))
                report = None
            if report is None:  # nothing moved: still report the press as handled
                with self._lock:
                    self._last_press = press
                    self._changed()
            return report is not None
        return False

    def _run_command(self, cmd: _Command) -> None:
        name, args, fut = cmd.name, cmd.args, cmd.future
        if not fut.set_running_or_notify_cancel():
            return  # the page that asked has gone
        why = None
        if cmd.stops < self._stops:
            why = "cancelled: a STOP came after it was sent"
        elif cmd.link is not None and cmd.link != self._control_link:
            why = "cancelled: the control link that sent it is gone"
        if why is not None:
            fut.set_exception(ConsoleError(why))
            return
        try:
            if name == "start":
                result: Any = self._start(*args)
            elif name == "move":
                result = self._operator_step(*args, strict=True)
            elif name == "retract":
                result = self._retract()
            elif name == "takeover":
                self._handle_takeover()
                result = None
            elif name == "close":
                self._shutdown()
                result = None
            else:
                result = None
        except ConsoleError as exc:
            self._event("warning", str(exc))
            fut.set_exception(exc)
            return
        except Exception as exc:
            fut.set_exception(exc)
            raise
        fut.set_result(result)

    def _next_increment(self) -> tuple[float, float, float, int] | None:
        now = time.monotonic()
        with self._lock:
            j = self._jog
            if j.pending is not None:
                out, j.pending = j.pending, None
                return out
            held = (j.push or j.rotate) and now - j.last_t <= self.config.hold_timeout_s
            if held and now - j.press_t >= self.config.repeat_delay_s:
                return (j.push, j.rotate, j.speed, j.press)
            if (j.push or j.rotate) and not held:
                j.push = j.rotate = 0.0  # the page went silent while a key was down
            return None

    # ------------------------------------------------------------------ trials
    def _env_for(self, mode: str, target: str, policy: str | None) -> tuple[Any, Any]:
        key = (policy or "manual", target)
        if key in self._envs:
            return self._envs[key], self._loaded.get(policy or "")
        if policy is None:
            cfg = self.manual_env
            over = self.env_overrides(target, cfg)
            cfg = cfg.replace(**flat_overrides(over)).replace(
                task={"target": target, "max_episode_steps": self.config.manual_max_steps}
            )
            env: Any = _NavRecorder(GuidewireNavEnv(cfg, platform=self.tap))
            loaded = None
        else:
            from kvd.agents.loading import load_policy, make_run_env  # torch and SB3

            path = self.policies[policy].path_for(target)
            if policy not in self._loaded or self._loaded[policy][0] != path:
                self._busy = f"loading policy {policy}"
                self._changed()
                try:
                    self._loaded[policy] = (path, load_policy(path))
                except (FileNotFoundError, ValueError) as exc:
                    raise ConsoleError(f"policy {policy}: {exc}") from exc
            loaded = self._loaded[policy]
            env_cfg = loaded[1].config.env
            over = self.env_overrides(target, env_cfg)
            try:
                env = make_run_env(
                    loaded[1], self.tap, nav_wrapper=_NavRecorder, **over, target=target
                )
            except ValueError as exc:
                raise ConsoleError(f"policy {policy}: {exc}") from exc
        self._envs[key] = env
        return env, loaded

    def _start(self, mode: str, target: str, policy: str | None) -> dict[str, Any]:
        from kvd.hardware.errors import HardwareError

        t = self._trial
        if t is not None and t.active:
            raise ConsoleError(f"trial {t.number} is running: STOP it first")
        number = self._trials_done + 1
        seed = self.config.first_seed + number - 1
        t0 = time.perf_counter()
        with self._lock:
            self._busy = f"starting trial {number} ({mode}, {target}): segmentation and planning"
            self._selected_target = target
            self._changed()
        try:
            try:
                env, loaded = self._env_for(mode, target, policy)
            except (ValueError, ImportError) as exc:  # no such bench target, no YOLO, ...
                raise ConsoleError(f"could not start trial {number}: {exc}") from exc
            meta = {"target": target, "policy": policy}
            try:
                obs, traj = start_episode(env, seed=seed, meta=meta)
            except HardwareError:
                raise  # the bench failed while resetting: a fault (motors stopped)
            except (RuntimeError, ValueError) as exc:  # no tip found, planning failed ...
                raise ConsoleError(f"could not start trial {number}: {exc}") from exc
            if self.start_check is not None:
                try:
                    self.start_check(traj.reset_info)
                except RuntimeError as exc:
                    raise ConsoleError(f"trial {number} refused: {exc}") from exc
            if hasattr(self.inner, "odometry_mm"):
                self._odometry0 = float(self.inner.odometry_mm())
        finally:
            with self._lock:
                self._busy = None
                self._changed()
        rec = _recorder(env)
        episode = None
        if self.demos is not None:
            from kvd.console.demos import EpisodeRecord

            episode = EpisodeRecord()
            episode.start(rec.last_obs, rec.last_info, seed)
        trial = _Trial(
            number=number,
            mode=mode,
            target=target,
            policy=policy,
            seed=seed,
            env=env,
            policy_obj=None if loaded is None else loaded[1],
            traj=traj,
            obs=obs,
            started_wall=t0,
            started_at=_dt.datetime.now().isoformat(timespec="seconds"),
            episode=episode,
            trail=deque(maxlen=self.config.trail_max),
            last_info=dict(traj.reset_info),
        )
        trial.trail.append(np.asarray(traj.reset_info["tip_px"], dtype=np.float64))
        with self._lock:
            self._trial = trial
            self._last_step = None
            self._jog.pending = None
            self._changed()
        self._event(
            "info",
            f"trial {number} started: {mode}{'' if policy is None else ' ' + policy}, {target}, "
            f"seed {seed}, path {traj.reset_info.get('path_length_px', 0):.0f} px",
        )
        self._publish(self.tap.last_frame)
        return {"trial": number}

    def _policy_step(self, t: _Trial) -> None:
        t0 = time.perf_counter()
        action = policy_action(t.policy_obj, t.obs, True)
        t1 = time.perf_counter()
        self._env_step(t, action, "policy", 1000.0 * (t1 - t0))

    def _operator_step(
        self,
        translation_mm: float,
        rotation_deg: float,
        *,
        strict: bool = False,
        press: int | None = None,
    ) -> dict[str, Any] | None:
        """One operator move as an env step; None (and an event) when it cannot run.

        ``press`` (a key press of the page) is reported done in the same state update that
        counts the move, so a page never sees the move without the press that made it.
        """
        t = self._trial
        if self._fault is not None:
            raise ConsoleError(f"fault: {self._fault}")
        if t is None or not t.active:
            msg = "no trial is running: start a manual trial first"
            if strict:
                raise ConsoleError(msg)
            self._event("warning", msg)
            return None
        if t.mode == "autonomous":
            msg = "the policy is driving: take over first"
            if strict:
                raise ConsoleError(msg)
            self._event("warning", msg)
            return None
        cfg = t.env.unwrapped.config.task
        s_mm, r_deg = cfg.max_translation_mm, cfg.max_rotation_deg
        if abs(translation_mm) > s_mm + 1e-9 or abs(rotation_deg) > r_deg + 1e-9:
            raise ConsoleError(
                f"move ({translation_mm:+g} mm, {rotation_deg:+g} deg) exceeds the per-step "
                f"limits S = {s_mm:g} mm, R = {r_deg:g} deg"
            )
        if not cfg.limits.in_range(self.inner.accumulated_translation_mm + translation_mm):
            # Out of the movement range: the platform's own guard refuses it, nothing moves.
            report = self.platform.move(translation_mm, rotation_deg)
            if not (report.refused or report.interrupted):
                raise RuntimeError(
                    "the platform executed a move outside the console's movement range "
                    f"[-{cfg.backward_range_mm:g}, {cfg.forward_range_mm:g}] mm"
                )
            result = {
                "refused": report.refused,
                "interrupted": report.interrupted,
                "message": report.message,
                "translation_mm": report.translation_mm,
                "rotation_deg": report.rotation_deg,
                "commanded_translation_mm": translation_mm,
                "commanded_rotation_deg": rotation_deg,
                "motor_time_ms": report.motor_time_ms,
                "stalled": False,
            }
            with self._lock:
                self._last_report = result
                self._moves += 1
                if press is not None:
                    self._last_press = press
            self._event("refused", f"refused: {report.message}")
            return result
        action = np.array([translation_mm / s_mm, rotation_deg / r_deg], dtype=np.float32)
        return self._env_step(t, action, "operator", 0.0, press)

    def _env_step(
        self,
        t: _Trial,
        action: np.ndarray,
        actor: str,
        policy_ms: float,
        press: int | None = None,
    ) -> dict:
        self.platform.last_report = None
        t1 = time.perf_counter()
        obs, reward, terminated, truncated, info = t.env.step(action)
        t2 = time.perf_counter()
        record = record_step(
            t.traj, t.env, action, reward, terminated, truncated, info, policy_ms, t2 - t1
        )
        moved = self.platform.last_report
        record["actor"] = actor
        record["interrupted"] = bool(moved is not None and moved.interrupted)
        t.obs = obs
        rec = _recorder(t.env)
        if t.episode is not None:
            t.episode.add(rec.last_obs, action, reward, terminated, truncated, rec.last_info, actor)
        t.motor_ms += float(info.get("motor_time_ms", 0.0))
        t.trail.append(np.asarray(info["tip_px"], dtype=np.float64))
        t.last_info = dict(record)
        report = {
            "step": record["step"],
            "actor": actor,
            "action": record["action"],
            "reward": float(reward),
            "translation_mm": record["translation_mm"],
            "rotation_deg": record["rotation_deg"],
            "commanded_translation_mm": record["commanded_translation_mm"],
            "commanded_rotation_deg": record["commanded_rotation_deg"],
            "stalled": record["stalled"],
            "refused": bool(record.get("out_of_range")),
            "interrupted": record["interrupted"],
            "motor_time_ms": record["motor_time_ms"],
            "distance_to_target_mm": record["distance_to_target_mm"],
            "distance_to_target_px": record["distance_to_target_px"],
            "is_success": record["is_success"],
            "tip_px": record["tip_px"],
        }
        with self._lock:
            self._last_step = report
            self._last_report = report
            self._moves += 1
            if press is not None:
                self._last_press = press
            self._changed()
        if record["stalled"]:
            self._event("warning", f"step {record['step']}: the wire stalled")
        if record.get("out_of_range"):
            self._event("refused", f"step {record['step']}: refused, out of the movement range")
        self._publish(self.tap.last_frame)
        if terminated or truncated:
            if info.get("is_success"):
                reason = "reached the target"
            elif info.get("out_of_range"):
                reason = "out of the movement range"
            else:
                reason = "step limit"
            self._end_trial(reason)
        return report

    def _handle_takeover(self) -> None:
        t = self._trial
        self._clear_interrupt()
        with self._lock:
            if t is None or not t.active or t.mode != "autonomous":
                raise ConsoleError("no autonomous trial is running (it ended before the take-over)")
            t.mode = "takeover"
            t.takeover_step = t.traj.n_steps
            # The operator's increments are small steps: give the rest of the trial the
            # manual step limit (the env reads its config at every step).
            nav = t.env.unwrapped
            steps = nav.config.task.max_episode_steps
            limit = max(steps, t.traj.n_steps + self.config.manual_max_steps)
            nav.config = nav.config.replace(task={"max_episode_steps": limit})
            self._changed()
        self._event("info", f"trial {t.number}: the operator took over at step {t.takeover_step}")

    def _handle_stop(self) -> None:
        with self._lock:
            reason, self._stop_reason = self._stop_reason, None
        t = self._trial
        if t is not None and t.active:
            self._end_trial(f"stopped: {reason}")
        self._clear_interrupt()
        with self._lock:
            self._changed()

    def _clear_interrupt(self) -> None:
        """Let motion run again (the operator acted after a STOP), unless a newer STOP waits."""
        with self._lock:
            if self._stop_reason is None:
                self.interrupt.clear()

    def _end_trial(self, reason: str) -> None:
        t = self._trial
        if t is None or not t.active or t.end_reason:
            return
        wall_s = time.perf_counter() - t.started_wall
        t.end_reason = reason  # also guards against ending twice (an error while saving)
        t.wall_s = wall_s
        with self._lock:
            self._jog.push = self._jog.rotate = 0.0
            self._jog.pending = None
        minari_ref = None
        if t.episode is not None and t.episode.n_steps > 0:
            nav = t.env.unwrapped
            try:
                did, index = self.demos.write(
                    t.episode,
                    name=env_name(nav.config),
                    observation_space=nav.observation_space,
                    action_space=nav.action_space,
                    env_kwargs=_env_kwargs(nav.config),
                    description=f"kvd console session {self.out_dir.name} ({self.info}).",
                )
                minari_ref = {"dataset_id": did, "episode": index}
            except Exception as exc:  # the trial file is written regardless
                self._event("error", f"trial {t.number}: demonstration not written: {exc}")
        t.traj.meta.update(
            trial={
                "trial": t.number,
                "mode": t.mode,
                "target": t.target,
                "policy": t.policy,
                "seed": t.seed,
                "started_at": t.started_at,
                "end_reason": reason,
                "wall_time_s": wall_s,
                "motor_time_s": t.motor_ms / 1000.0,
                "takeover_step": t.takeover_step,
                "time_scale": None
                if self.info.get("platform") == "bench"
                else self.config.chunk.time_scale,
                "minari": minari_ref,
                **{k: v for k, v in self.info.items() if k in ("platform", "phantom", "tip")},
            }
        )
        try:
            path = t.traj.save(trial_path(self.out_dir, t.number))
        finally:
            with self._lock:  # saved (or failed to): the trial is over either way
                t.active = False
                self._trials_done = t.number
                self._changed()
        outcome = "reached the target" if t.traj.success else "target not reached"
        self._event(
            "success" if t.traj.success else "info",
            f"trial {t.number} ended ({reason}): {outcome} in {t.traj.n_steps} steps, "
            f"{wall_s:.1f} s, motor {t.motor_ms / 1000:.1f} s; saved {path.name}",
        )

    def _retract(self) -> dict[str, Any]:
        t = self._trial
        if t is not None and t.active:
            raise ConsoleError(f"trial {t.number} is running: STOP it before retracting")
        if self._odometry0 is not None and hasattr(self.inner, "resync_translation"):
            self.inner.resync_translation(self._odometry0)
        step = self.manual_env.task.max_translation_mm
        with self._lock:
            self._busy = "retracting"
            self._changed()
        try:
            r = retract(self.platform, step)
        finally:
            with self._lock:
                self._busy = None
                self._changed()
        self._publish(self._capture())
        text = (
            f"retracted {r.translation_mm:+.1f} mm in {r.moves} moves"
            if r.complete
            else f"retraction stopped: {r.message} ({r.remaining_mm:+.1f} mm left)"
        )
        self._event("info" if r.complete else "warning", text)
        return dataclasses.asdict(r)

    def _shutdown(self) -> None:
        self._handle_stop()
        if self._fault is None:
            try:
                self._retract()
            except Exception as exc:
                self._event("error", f"retraction at close failed: {exc}")

    def _set_fault(self, exc: BaseException) -> None:
        text = f"{type(exc).__name__}: {exc}"
        stop = getattr(getattr(self.inner, "driver", None), "stop", None)
        if callable(stop):
            stop()  # the bench: motors off now (the driver stops on its own errors too)
        with self._lock:
            self._fault = text
            self._jog.push = self._jog.rotate = 0.0
            self._jog.pending = None
            self._changed()
        self._event("error", f"FAULT: {text}; motors stopped, motion refused until restart")
        try:
            self._end_trial(f"error: {text}")
        except Exception as exc2:
            self._event("error", f"saving the trial failed: {exc2}")

    # ------------------------------------------------------------------ live view
    def _capture(self) -> np.ndarray:
        return self.inner.capture()

    def _on_chunk(self) -> None:
        if self._live_due():
            self._publish(self._capture())

    def _publish(self, frame: np.ndarray | None) -> None:
        """Make ``frame`` the live view, with what the running (or last) trial knows."""
        if frame is None:
            return
        t = self._trial
        tip = target = None
        path = trail = np.zeros((0, 2))
        contours: tuple[np.ndarray, ...] = ()
        if t is not None:
            vessels = t.env.unwrapped.knowledge.vessels
            if vessels is not None:
                if self._contours[0] != id(vessels):
                    self._contours = (id(vessels), mask_contours(vessels.mask))
                contours = self._contours[1]
        if t is not None and (t.active or self._selected_target == t.target):
            tip = np.asarray(t.last_info["tip_px"], dtype=np.float64)
            trail = np.array(t.trail)
            path = np.asarray(t.env.unwrapped.path.resampled_px)
            target = np.asarray(t.last_info["target_px"], dtype=np.float64)
        elif self._selected_target in self.targets_px:
            target = np.array(self.targets_px[self._selected_target])
        with self._lock:
            self._view = ViewFrame(
                seq=self._view.seq + 1,
                frame=frame,
                tip_px=tip,
                trail_px=trail,
                path_px=path,
                target_px=target,
                contours_px=contours,
            )
            self._view_t = time.monotonic()
            self._changed()


def _fail(fut: Future, text: str) -> int:
    """Fail a queued command's future with ``text`` (1), or 0 when its page cancelled it."""
    if not fut.set_running_or_notify_cancel():
        return 0
    fut.set_exception(ConsoleError(text))
    return 1


def _env_kwargs(cfg: EnvConfig) -> dict[str, Any]:
    """The scalar settings of a nav env config by dotted path (``task.target`` ...; the
    dataset's description names them)."""
    out: dict[str, Any] = {}

    def walk(data: dict[str, Any], prefix: str) -> None:
        for k, v in data.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            elif isinstance(v, (int, float, str, bool)) or v is None:
                out[prefix + k] = v
            elif isinstance(v, list) and all(isinstance(x, (int, float)) for x in v):
                out[prefix + k] = list(v)

    walk(to_dict(cfg), "")
    return out
