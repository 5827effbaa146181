"""Vessel phantoms: centerline trees with radii, a lumen SDF, named targets, start pose."""

from kvd.phantom.geometry import ARCH_TYPES, TARGETS, ArchParams, Vessel
from kvd.phantom.phantom import Phantom
from kvd.phantom.sdf import SDFGrid, sdf_lookup

__all__ = ["ARCH_TYPES", "TARGETS", "ArchParams", "Phantom", "SDFGrid", "Vessel", "sdf_lookup"]
