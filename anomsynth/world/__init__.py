"""Procedural off-road world: RUGD-like frames with pixel labels and clean (anomaly-free) twins."""

from anomsynth.world.scene import Scene, render_scene

__all__ = ["Scene", "render_scene"]
