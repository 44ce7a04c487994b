"""The IFFNeRF-style ray-query localiser (paper Sec. 3.1): token grids of any patch backbone query the
scene's candidate rays; the best rays give the camera pose.

Public entry points: :func:`train_scene_localiser` (train / reuse on a built scene), :func:`scorer`
(score the ray cache for a token grid and localise it), :func:`pose_from_rays` (the pose solver),
:data:`PRESETS` (``tiny`` / ``cpu`` / ``full``). Direction convention: histscene.neural.rays (u points from the
surface point towards the camera). docs/NEURAL.md "The localiser".
"""

from histscene.localise.config import PRESETS, LocaliserConfig, get_preset
from histscene.localise.pose import RayPose, no_roll_rotation, pose_from_rays
from histscene.localise.scene import scorer, token_grids, train_scene_localiser
from histscene.localise.train import RayScorer, TrainedLocaliser, load_localiser, ray_target, train_localiser

__all__ = [
    "PRESETS",
    "LocaliserConfig",
    "RayPose",
    "RayScorer",
    "TrainedLocaliser",
    "get_preset",
    "load_localiser",
    "no_roll_rotation",
    "pose_from_rays",
    "ray_target",
    "scorer",
    "token_grids",
    "train_localiser",
    "train_scene_localiser",
]
