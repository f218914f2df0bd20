"""The differentiable learners (BPTT, SHAC, SHA2C) and their networks (SPEC.md section 9).

>>> import gymnasium as gym, diffaero_envs
>>> from diffaero_envs.learners import SHAC
>>> env = gym.make_vec("DiffAero/PositionControl-v0", num_envs=256, seed=0)
>>> learner = SHAC(env).learn(total_steps=2_000_000)  # doctest: +SKIP
"""

from diffaero_envs.learners.base import (
    Learner,
    LearnerConfig,
    NonFiniteGradientError,
    evaluate_policy,
)
from diffaero_envs.learners.bptt import BPTT, BPTTConfig
from diffaero_envs.learners.checkpoint import CheckpointError
from diffaero_envs.learners.sha2c import SHA2C, SHA2CConfig
from diffaero_envs.learners.shac import SHAC, SHACConfig
from diffaero_envs.learners.signals import StopRequest

ALGORITHMS = {"bptt": BPTT, "shac": SHAC, "sha2c": SHA2C}

__all__ = [
    "ALGORITHMS",
    "BPTT",
    "SHA2C",
    "SHAC",
    "BPTTConfig",
    "CheckpointError",
    "Learner",
    "LearnerConfig",
    "NonFiniteGradientError",
    "SHA2CConfig",
    "SHACConfig",
    "StopRequest",
    "evaluate_policy",
]
