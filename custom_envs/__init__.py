"""Gymnasium environments this project provides itself.

`register_envs()` makes them known to `gymnasium.make` under the ids estool used.
"""

import gymnasium

ENTRY_POINTS = {
    "CartPoleSwingUp-v0": ("custom_envs.cartpole_swingup:CartPoleSwingUpEnv", {}),
    "RacecarBulletEnv-v0": ("custom_envs.racecar:RacecarEnv", {}),
    "MinitaurBulletEnv-v0": ("custom_envs.minitaur:MinitaurEnv", {"payload": None}),
    "MinitaurDuckBulletEnv-v0": ("custom_envs.minitaur:MinitaurEnv", {"payload": "duck"}),
    "MinitaurBallBulletEnv-v0": ("custom_envs.minitaur:MinitaurEnv", {"payload": "ball"}),
    "KukaBulletEnv-v0": ("custom_envs.kuka_grasping:KukaGraspingEnv", {}),
}


def register_envs():
    """Register this package's environments with gymnasium (idempotent)."""
    for env_id, (entry_point, kwargs) in ENTRY_POINTS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry_point, kwargs=kwargs)
