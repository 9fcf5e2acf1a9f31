"""The Meta-World arm, one package: the environments `metaworld-reach` and `metaworld-push` (env.py), the
scripted data policy (scripted.py) and the dynamics frame with the puck seen from the hand (dynamics.py). The
simulator wrapper is torch-free, shared with the runner: `cape_sims.metaworld`. Importing the package registers
every part with the registry that needs it.

    from cape.envs.metaworld import MetaWorldPush
    env = MetaWorldPush(image_size=96)
"""

from cape.envs.metaworld import dynamics  # noqa: F401  (registers the frame)
from cape.envs.metaworld.env import (
    HAND_SHAPING,
    HOLD_STEPS,
    SPECS,
    STEP_MOVE,
    SUCCESS_HAND,
    SUCCESS_OBJECT,
    MetaWorldPush,
    MetaWorldReach,
    StraightToGoal,
    hand_move,
)

__all__ = ["HAND_SHAPING", "HOLD_STEPS", "SPECS", "STEP_MOVE", "SUCCESS_HAND", "SUCCESS_OBJECT",
           "MetaWorldPush", "MetaWorldReach", "StraightToGoal", "hand_move"]
