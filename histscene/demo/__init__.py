"""The demo: a procedural landmark rendered by histscene at known poses, for offline, measurable builds.

Public entry points: ``build_scene`` / ``load_scene`` (the primitives), ``render_view`` (RGB, depth and
landmark mask from any pose), ``point_surface_distance`` / ``surface_normal_at`` (checks against the true
surfaces), ``PRESETS`` and ``generate`` (the dataset images and the truth folder).
"""

from histscene.demo.generate import PRESETS, DemoPreset, generate, get_preset
from histscene.demo.render import render_view
from histscene.demo.scene import DemoScene, load_scene, point_surface_distance, surface_normal_at
from histscene.demo.world import build_scene

__all__ = [
    "PRESETS",
    "DemoPreset",
    "DemoScene",
    "build_scene",
    "generate",
    "get_preset",
    "load_scene",
    "point_surface_distance",
    "render_view",
    "surface_normal_at",
]
