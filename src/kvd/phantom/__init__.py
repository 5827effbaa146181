"""Vessel phantoms: centerline trees with radii, a lumen SDF, named targets, start pose."""

from kvd.phantom.sdf import SDFGrid, sdf_lookup

__all__ = ["SDFGrid", "sdf_lookup"]
