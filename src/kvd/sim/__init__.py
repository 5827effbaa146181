"""Simulated bench: guidewire physics, the top camera and the robot platform built on them."""

from kvd.sim.camera import Appearance, AppearanceConfig, CameraConfig, SimCamera
from kvd.sim.platform import GroundTruth, SimPlatform, StartJitterConfig

__all__ = [
    "Appearance",
    "AppearanceConfig",
    "CameraConfig",
    "GroundTruth",
    "SimCamera",
    "SimPlatform",
    "StartJitterConfig",
]
