"""diffaero_envs: batched, differentiable quadrotor environments in PyTorch.

Importing the package registers every environment id with Gymnasium::

    import gymnasium as gym
    import diffaero_envs  # noqa: F401

    env = gym.make("DiffAero/PositionControl-v0")
    venv = gym.make_vec("DiffAero/PositionControl-v0", num_envs=4096, device="cpu")

Multi-agent tasks are PettingZoo ``ParallelEnv`` s::

    env = diffaero_envs.parallel_env("DiffAero/MultiAgentPositionControl-v0", n_agents=4)
"""

from diffaero_envs.core.allocator import keep_freed_memory
from diffaero_envs.core.batched_env import BatchedEnv
from diffaero_envs.core.parallel_env import parallel_env
from diffaero_envs.registration import ENV_TABLE, make_single, make_vector, register_all

__version__ = "0.1.0"

register_all()

__all__ = [
    "ENV_TABLE",
    "BatchedEnv",
    "__version__",
    "keep_freed_memory",
    "make_single",
    "make_vector",
    "parallel_env",
]
