"""Conformance helpers that users can run on their own tasks and envs.

>>> import gymnasium as gym, diffaero_envs
>>> from diffaero_envs.testing import check_vector_env
>>> check_vector_env(gym.make_vec("DiffAero/PositionControl-v0", num_envs=4))
"""

from diffaero_envs.testing.vector_env_checker import check_vector_env

__all__ = ["check_vector_env"]
