"""Thin adapters to RL libraries (installed as ``diffaero_envs.wrappers``).

Each adapter lives in its own module and imports its library lazily, so importing this package
never requires Stable-Baselines3, rsl_rl or TorchRL.
"""
