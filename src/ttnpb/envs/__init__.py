"""Gymnasium environments. Registration is explicit (no import side effects)::

    import gymnasium as gym
    from ttnpb.envs import register_envs

    register_envs()
    env = gym.make("ttnpb/Wipe-v0", surface="foam", task=1)

Gymnasium 1.x has no plugin entry point that it loads by itself, so :func:`register_envs` is the one way
in; calling it twice is harmless.
"""

from __future__ import annotations

WIPE_ENV_ID = "ttnpb/Wipe-v0"


def register_envs() -> list[str]:
    """Register ``ttnpb/Wipe-v0`` (:class:`ttnpb.envs.wipe.WipeEnv`) with Gymnasium; returns the ids."""
    import gymnasium

    if WIPE_ENV_ID not in gymnasium.registry:
        gymnasium.register(id=WIPE_ENV_ID, entry_point="ttnpb.envs.wipe:WipeEnv")
    return [WIPE_ENV_ID]


__all__ = ["WIPE_ENV_ID", "register_envs"]
