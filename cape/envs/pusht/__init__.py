"""PushT, one package: the environment (env.py), its scripted data policy (scripted.py), the dynamics frame in
the block's own axes (dynamics.py), the T's keypoints as derived state features (features.py) and hard
negatives rendered by the simulator (hard_negatives.py). The simulator wrapper itself is torch-free, shared with
the runner: `cape_sims.pusht`. Importing the package registers every part with the registry that needs it.

    from cape.envs.pusht import PushT
    env = PushT(image_size=96)
"""

from cape.envs.pusht import dynamics, features, hard_negatives  # noqa: F401  (each registers itself)
from cape.envs.pusht.env import (
    HOLD_STEPS,
    SPEC,
    PrivilegedPusher,
    PushT,
    StraightToGoal,
    block_centre,
    goal_distance,
    goal_errors,
    is_block_moving,
    reset_to_state,
    straight_line,
)

__all__ = ["HOLD_STEPS", "SPEC", "PrivilegedPusher", "PushT", "StraightToGoal", "block_centre", "goal_distance",
           "goal_errors", "is_block_moving", "reset_to_state", "straight_line"]
