"""histscene: relocalise historic photographs in contemporary 3D reconstructions.

The small public API: scene configs and folders, poses, and the evaluator.
"""

from histscene.config import SceneConfig, get_scene_config, load_config
from histscene.geometry import Pose, Sim3
from histscene.layout import SceneLayout

__version__ = "0.1.0"

__all__ = ["Pose", "SceneConfig", "SceneLayout", "Sim3", "__version__", "get_scene_config", "load_config"]
