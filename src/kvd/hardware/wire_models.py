"""What emulated motors move: a kinematic stand-in wire or a SimPlatform, and its camera frames."""

from __future__ import annotations

import abc
import math
import threading
from typing import Any

import cv2
import numpy as np

from kvd.hardware.camera import FrameSource
from kvd.platform import Calibration


class WireModel(abc.ABC):
    """What the emulated motors move: a kinematic stand-in or a :class:`kvd.sim.SimPlatform`."""

    def __init__(self) -> None:
        self.lock = threading.RLock()  # emulator threads move it while the test thread reads frames

    @property
    @abc.abstractmethod
    def calibration(self) -> Calibration:
        """Calibration of :meth:`frame`."""

    @abc.abstractmethod
    def reset(self, rotation_deg: float = 0.0) -> None:
        """Back to the start."""

    @abc.abstractmethod
    def translate(self, translation_mm: float) -> float:
        """Push (+) or pull (-) at the base; returns the executed translation."""

    @abc.abstractmethod
    def rotate(self, rotation_deg: float) -> float:
        """Turn at the base; returns the executed rotation."""

    @abc.abstractmethod
    def frame(self) -> np.ndarray:
        """A mono uint8 top-camera frame of the current state."""

    @property
    @abc.abstractmethod
    def inserted_mm(self) -> float:
        """Net translation since the start."""


class KinematicWire(WireModel):
    """A straight wire with a bent tip: the tip moves along a line, rotation swings the bend.

    Args:
        start_mm: Access point on the plane (x, y).
        direction: Insertion direction on the plane (normalised here).
        calibration: Frame geometry of :meth:`frame`.
        tip_length_mm: Length of the bent tip drawn in frames.
    """

    def __init__(
        self,
        start_mm: tuple[float, float] = (64.0, 4.0),
        direction: tuple[float, float] = (0.0, 1.0),
        calibration: Calibration | None = None,
        tip_length_mm: float = 5.0,
    ) -> None:
        super().__init__()
        d = np.asarray(direction, dtype=np.float64)
        self.start_mm = np.asarray(start_mm, dtype=np.float64)
        self.direction = d / np.linalg.norm(d)
        self._calibration = calibration or Calibration(0.5, (0.0, 128.0), 256, 256)
        self.tip_length_mm = tip_length_mm
        self._inserted_mm = 0.0
        self.rotation_deg = 0.0

    @property
    def calibration(self) -> Calibration:
        return self._calibration

    @property
    def inserted_mm(self) -> float:
        return self._inserted_mm

    def reset(self, rotation_deg: float = 0.0) -> None:
        with self.lock:
            self._inserted_mm = 0.0
            self.rotation_deg = rotation_deg

    def translate(self, translation_mm: float) -> float:
        with self.lock:
            self._inserted_mm += translation_mm
            return translation_mm

    def rotate(self, rotation_deg: float) -> float:
        with self.lock:
            self.rotation_deg += rotation_deg
            return rotation_deg

    def tip_mm(self) -> np.ndarray:
        """Plane position (x, y) of the end of the straight part."""
        return self.start_mm + self.direction * max(self._inserted_mm, 0.0)

    def frame(self) -> np.ndarray:
        with self.lock:
            cal = self._calibration
            image = np.full((cal.height_px, cal.width_px), 200, np.uint8)
            base, tip = cal.mm_to_px(self.start_mm), cal.mm_to_px(self.tip_mm())
            normal = np.array([-self.direction[1], self.direction[0]])
            # A 45 deg bend seen from above: its sideways offset follows cos(rotation).
            bend = self.direction * math.cos(math.pi / 4) + normal * math.sin(
                math.pi / 4
            ) * math.cos(math.radians(self.rotation_deg))
            hook = cal.mm_to_px(self.tip_mm() + bend * self.tip_length_mm)
            pts = np.round(np.stack([base, tip, hook])).astype(np.int32)
            cv2.polylines(image, [pts.reshape(-1, 1, 2)], False, 40, 3, cv2.LINE_AA)
            return image


class SimWire(WireModel):
    """Adapter: a :class:`kvd.sim.SimPlatform` (rod physics + camera) as the emulated wire."""

    def __init__(self, platform: Any) -> None:
        super().__init__()
        self.platform = platform

    @classmethod
    def default(cls, **kwargs: Any) -> SimWire:
        """A SimPlatform on the default phantom (needs :mod:`kvd.sim`)."""
        from kvd.sim import SimPlatform

        return cls(SimPlatform(**kwargs))

    @property
    def calibration(self) -> Calibration:
        return self.platform.calibration

    @property
    def inserted_mm(self) -> float:
        return float(self.platform.accumulated_translation_mm)

    def reset(self, rotation_deg: float = 0.0) -> None:
        with self.lock:
            self.platform.reset(rotation_deg=rotation_deg)

    def translate(self, translation_mm: float) -> float:
        return self._move_in_steps(translation_mm, 0)

    def rotate(self, rotation_deg: float) -> float:
        return self._move_in_steps(rotation_deg, 1)

    def _move_in_steps(self, amount: float, axis: int) -> float:
        # The true motion of an emulated motor can exceed the sim's per-step S / R a little
        # (a wrong eps on the host); split it instead of letting the sim refuse it.
        limits = self.platform.limits
        step = limits.max_translation_mm if axis == 0 else limits.max_rotation_deg
        done, remaining = 0.0, amount
        with self.lock:
            while abs(remaining) > 1e-9:
                chunk = math.copysign(min(step, abs(remaining)), remaining)
                report = (
                    self.platform.move(chunk, 0.0) if axis == 0 else self.platform.move(0.0, chunk)
                )
                executed = report.translation_mm if axis == 0 else report.rotation_deg
                done += float(executed)
                remaining -= chunk
                if report.refused:
                    break
        return done

    def frame(self) -> np.ndarray:
        with self.lock:
            return self.platform.capture()


class SimFrameSource(FrameSource):
    """Camera frames of an emulated wire, so the bench pipeline sees the emulated motion."""

    def __init__(self, wire: WireModel) -> None:
        self.wire = wire
        self._connected = False

    def connect(self) -> None:
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    def read(self) -> np.ndarray:
        return np.array(self.wire.frame(), dtype=np.uint8, copy=True)
