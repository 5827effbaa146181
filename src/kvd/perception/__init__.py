"""Perception: vessel segmentation (FR-UNet) and guidewire tip detection (import-light, no torch)."""
