"""Feeding-robot model shared by the simulated and the real bench: motor timing and movement range.

Motor times follow the paper's equations ("Actions" section):

    T_P = 60000 S / (2 pi rpm d (r + eps))      [ms, translation S in mm]
    T_R = 60000 theta / (360 rpm d c)           [ms, rotation theta in deg]

with the motor speed ``rpm``, the reduction ratio ``d`` (output turns per motor turn), the
friction-wheel radius ``r`` (mm), the calibrated correction ``eps`` (mm) and the gear
diameter ratio ``c`` between driving and driven gear of the rotation stage.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class MotorConfig:
    """Motor and transmission parameters of the serial feeding robot.

    Defaults are a plausible desktop robot (20 mm push ~1.2 s, 90 deg turn ~1.5 s), not the
    paper's (unpublished) values; set them from your robot's datasheet and calibration.
    """

    push_rpm: float = 1000.0
    rotate_rpm: float = 1000.0
    reduction_ratio: float = 0.02  # d
    wheel_radius_mm: float = 8.0  # r
    wheel_correction_mm: float = 0.2  # eps, measured by calibration
    gear_ratio: float = 0.5  # c

    def __post_init__(self) -> None:
        for name in ("push_rpm", "rotate_rpm", "reduction_ratio", "wheel_radius_mm", "gear_ratio"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"MotorConfig.{name} must be a finite number > 0, got {value!r}")
        if not math.isfinite(self.wheel_correction_mm) or (
            self.wheel_radius_mm + self.wheel_correction_mm <= 0
        ):
            raise ValueError(
                "MotorConfig.wheel_correction_mm must keep wheel_radius_mm + wheel_correction_mm > 0, "
                f"got {self.wheel_correction_mm!r}"
            )


def translation_time_ms(distance_mm: float, motor: MotorConfig) -> float:
    """Push-pull motor time T_P (ms) to move the wire ``|distance_mm|`` at constant speed."""
    return (
        60000.0
        * abs(distance_mm)
        / (
            2.0
            * math.pi
            * motor.push_rpm
            * motor.reduction_ratio
            * (motor.wheel_radius_mm + motor.wheel_correction_mm)
        )
    )


def rotation_time_ms(angle_deg: float, motor: MotorConfig) -> float:
    """Rotation motor time T_R (ms) to turn the wire ``|angle_deg|``."""
    return (
        60000.0
        * abs(angle_deg)
        / (360.0 * motor.rotate_rpm * motor.reduction_ratio * motor.gear_ratio)
    )


@dataclass(frozen=True)
class ActionLimits:
    """Per-step limits and the movement range of the paper.

    Attributes:
        max_translation_mm: S, the largest push/pull of one step (paper: 20 mm).
        max_rotation_deg: R, the largest rotation of one step (paper: 90 deg).
        forward_range_mm: d_f, the largest accumulated forward translation from the start.
        backward_range_mm: d_b, the largest accumulated backward translation from the start.
    """

    max_translation_mm: float = 20.0
    max_rotation_deg: float = 90.0
    forward_range_mm: float = 400.0
    backward_range_mm: float = 20.0

    def __post_init__(self) -> None:
        for name in (
            "max_translation_mm",
            "max_rotation_deg",
            "forward_range_mm",
            "backward_range_mm",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"ActionLimits.{name} must be a finite number > 0, got {value!r}")

    def in_range(self, accumulated_mm: float) -> bool:
        """Whether an accumulated translation lies inside [-d_b, d_f]."""
        return -self.backward_range_mm <= accumulated_mm <= self.forward_range_mm
