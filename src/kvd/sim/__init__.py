"""Simulated bench: guidewire physics, the top camera and the robot platform built on them."""

from kvd.sim.camera import (
    APPEARANCE_STYLES,
    FOREIGN_APPEARANCE,
    Appearance,
    AppearanceConfig,
    CameraConfig,
    SimCamera,
    appearance_style,
    foreign_style,
)
from kvd.sim.platform import GroundTruth, SimPlatform, StartJitterConfig

__all__ = [
    "APPEARANCE_STYLES",
    "FOREIGN_APPEARANCE",
    "Appearance",
    "AppearanceConfig",
    "CameraConfig",
    "GroundTruth",
    "SimCamera",
    "SimPlatform",
    "StartJitterConfig",
    "appearance_style",
    "foreign_style",
]
