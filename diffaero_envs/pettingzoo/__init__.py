"""PettingZoo-style modules of the multi-agent tasks (``from diffaero_envs.pettingzoo import ...``).

Each module exposes ``parallel_env(n_agents=4, num_envs=None, **kwargs)`` (the
:class:`~diffaero_envs.core.parallel_env.DiffAeroParallelEnv`), ``env(**kwargs)`` (its AEC
version through ``pettingzoo.utils.parallel_to_aec``, one world only) and ``raw_env`` (= ``env``),
as PettingZoo's own environment modules do::

    from diffaero_envs.pettingzoo import position_control_v0

    env = position_control_v0.parallel_env(n_agents=4)
"""

from diffaero_envs.pettingzoo import obstacle_avoidance_v0, position_control_v0

__all__ = ["obstacle_avoidance_v0", "position_control_v0"]
