"""The synthetic world: ray-traced catadioptric images with known ground truth.

Deterministic given a seed; used by the tests, the benchmarks, the demo and the synthetic driver.

* :mod:`panocal.synth.camera`: the default catadioptric camera;
* :mod:`panocal.synth.render`: the ray tracer and the defects of real images;
* :mod:`panocal.synth.boards`: checkerboards and ChArUco boards seen through the mirror;
* :mod:`panocal.synth.scene`: a textured room seen by a whole rig, with ground-truth points.
"""

from panocal.synth.boards import (
    BoardView,
    CharucoBoard,
    Checkerboard,
    board_shader,
    environment,
    random_board_poses,
    render_board_set,
    render_board_view,
)
from panocal.synth.camera import DEFAULT_SIZE, default_camera
from panocal.synth.render import ImageEffects, render_mirror_image
from panocal.synth.scene import Observations, Scene, SyntheticRig, World, make_scene, make_world, observe, render_rig

__all__ = [
    "BoardView", "CharucoBoard", "Checkerboard", "DEFAULT_SIZE", "ImageEffects", "Observations", "Scene",
    "SyntheticRig", "World", "board_shader", "default_camera", "environment", "make_scene", "make_world",
    "observe", "random_board_poses", "render_board_set", "render_board_view", "render_mirror_image", "render_rig",
]
