"""The synthetic world renderer: textured planar scenes, camera trajectories and exact ground
truth (poses, depth, texture-class labels). See `render_sequence` and `make_scene`."""
from momentba_plugin.synth.render import SyntheticRender, default_camera, make_scene, render_sequence, scene_names
from momentba_plugin.synth.textures import LABEL_NAMES
from momentba_plugin.synth.trajectories import MOTIONS
from momentba_plugin.synth.world import RenderedFrame, Scene

__all__ = ["SyntheticRender", "RenderedFrame", "Scene", "default_camera", "make_scene", "render_sequence",
           "scene_names", "LABEL_NAMES", "MOTIONS"]
