"""Stable-Baselines3 adapter: the batched torch env as an SB3 ``VecEnv`` (ECOSYSTEM.md section 3).

This is the package's one numpy boundary: observations leave as float32 arrays (a dict of them for
``Dict`` observation spaces, for ``MultiInputPolicy``), rewards as float32, ``dones`` as bool, and
``infos`` as one dict per env. For an env whose episode ended in this step the info holds

* ``"terminal_observation"``: the **pre-reset** observation (``info["final_obs"]`` of the env;
  the returned observation is already the first one of the next episode, SB3's same-step
  autoreset);
* ``"TimeLimit.truncated"``: ``truncated and not terminated`` (SB3 bootstraps only then);
* ``"episode"``: ``{"r": return, "l": length, "t": seconds}``, written by SB3's own
  ``VecMonitor`` and ``"is_success"``: the episode's success flag.

:class:`Sb3VecEnv` **is** a ``VecMonitor`` over the slots adapter :class:`Sb3SlotsVecEnv`, so the
episode statistics take SB3's own path: they count the undiscounted rewards below any
``VecNormalize``, ``model.ep_info_buffer`` fills, ``evaluate_policy`` reads them without warning,
and a user's own ``VecMonitor(Sb3VecEnv(vec))`` does not warn either (no slot claims to be
wrapped in a ``Monitor``; the outer monitor recounts the same episodes).

``render_mode="rgb_array"`` on the vector env gives ``get_images()``/``render()`` (one frame per
world, tiled by SB3), e.g. for SB3's ``VecVideoRecorder``.

Every step runs under ``torch.no_grad()``, so no autograd graph grows across SB3 rollouts; the env
is detached once at construction. Install the library with ``pip install "diffaero-envs[sb3]"``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from torch import Tensor

from diffaero_envs.wrappers._deps import require

_vec_env = require(
    "stable_baselines3.common.vec_env", "sb3", "diffaero_envs.wrappers.sb3 (Stable-Baselines3)"
)
_monitor = require("stable_baselines3.common.monitor", "sb3", "diffaero_envs.wrappers.sb3")

VecEnv = _vec_env.VecEnv
VecMonitor = _vec_env.VecMonitor
VecEnvIndices = None | int | Sequence[int]

__all__ = ["BatchedSlotsVecEnv", "Sb3SlotsVecEnv", "Sb3VecEnv"]


def float32_space(space: spaces.Space) -> spaces.Space:
    """The same Box (or Dict of Boxes) with float32 dtype, as SB3's buffers store observations."""
    if isinstance(space, spaces.Dict):
        return spaces.Dict({k: float32_space(v) for k, v in space.spaces.items()})
    if isinstance(space, spaces.Box):
        return spaces.Box(
            space.low.astype(np.float32), space.high.astype(np.float32), dtype=np.float32
        )
    raise TypeError(f"only Box and Dict observation spaces are supported, got {space}")


def to_numpy(obs: Tensor | dict[str, Tensor]) -> np.ndarray | dict[str, np.ndarray]:
    """A batched torch observation as float32 numpy (one host transfer per entry)."""
    if isinstance(obs, dict):
        return {k: to_numpy(v) for k, v in obs.items()}
    return obs.detach().to("cpu", torch.float32).numpy()


def numpy_row(
    obs: np.ndarray | dict[str, np.ndarray], i: int
) -> np.ndarray | dict[str, np.ndarray]:
    """Row ``i`` of a batched numpy observation, copied (SB3 keeps terminal observations)."""
    if isinstance(obs, dict):
        return {k: v[i].copy() for k, v in obs.items()}
    return obs[i].copy()


class BatchedSlotsVecEnv(VecEnv):
    """``VecEnv`` plumbing shared by adapters whose slots are rows of one batched env ``self.env``.

    ``get_attr`` returns the batched env's attribute once per requested index, ``env_method`` calls
    the method **once** and repeats its result per index, and ``set_attr`` sets the attribute on
    the batched env (all indices at once; a subset raises).
    """

    env: Any

    # -- VecEnv plumbing -------------------------------------------------------------------------
    def close(self) -> None:
        """Close the batched env."""
        self.env.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The batched env's attribute, once per requested index."""
        value = getattr(self.env, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute of the batched env (it is shared by all indices)."""
        chosen = list(self._get_indices(indices))
        if sorted(chosen) != list(range(self.num_envs)):
            raise ValueError(
                f"the {self.num_envs} SB3 slots share one batched env, so set_attr applies "
                f"to all of them; got indices {chosen}"
            )
        setattr(self.env, attr_name, value)

    def env_method(
        self,
        method_name: str,
        *method_args: Any,
        indices: VecEnvIndices = None,
        **method_kwargs: Any,
    ) -> list[Any]:
        """Call a method of the batched env once; its result is repeated per index."""
        result = getattr(self.env, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        """True for SB3's ``Monitor`` (the adapter writes Monitor's episode infos), else False."""
        answer = wrapper_class is _monitor.Monitor
        return [answer for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        """Rendering is not supported by the batched env."""
        raise NotImplementedError("the batched env does not render images")


class Sb3SlotsVecEnv(BatchedSlotsVecEnv):
    """The rows of a batched torch vector env with same-step autoreset as SB3 ``VecEnv`` slots.

    Args:
        env: a ``gym.make_vec("DiffAero/...", num_envs=N, device=...)`` env (any torch
            ``VectorEnv`` with ``AutoresetMode.SAME_STEP``, ``info["final_obs"]`` and
            ``info["episode_stats"]["success"]`` of this package's contract).

    It writes no ``info["episode"]`` (its :class:`Sb3VecEnv` monitor does) and tells SB3 that no
    slot is ``Monitor``-wrapped. See :class:`BatchedSlotsVecEnv` for
    ``get_attr``/``set_attr``/``env_method``; ``seed(s)`` seeds the env's generator with ``s``
    at the next ``reset()`` (one generator serves all rows).

    """

    def __init__(self, env: Any) -> None:
        mode = getattr(env, "metadata", {}).get("autoreset_mode")
        if mode != AutoresetMode.SAME_STEP:
            raise ValueError(
                f"Sb3VecEnv needs a same-step autoreset env (AutoresetMode.SAME_STEP), got {mode}; "
                "build it with the default autoreset_mode (not NEXT_STEP, DISABLED or "
                "autoreset=False)"
            )
        self.env = env
        self.device = torch.device(getattr(env, "device", "cpu"))
        self.render_mode = getattr(env, "render_mode", None)  # read by VecEnv.__init__
        super().__init__(
            env.num_envs,
            float32_space(env.single_observation_space),
            env.single_action_space,
        )
        self._actions: Tensor | None = None
        if hasattr(env, "detach"):
            env.detach()  # a graph left by earlier differentiable use must not leak in

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        """False: no slot is wrapped (a ``VecMonitor`` above counts the episodes)."""
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        """One ``[H, W, 3]`` uint8 frame per env (``render_mode="rgb_array"``).

        A task whose renderer draws a single world (Racing) gives that one frame.

        Raises:
            RuntimeError: the vector env was built without ``render_mode="rgb_array"``.

        """
        if self.render_mode != "rgb_array":
            raise RuntimeError(
                "get_images() needs the vector env built with render_mode='rgb_array', "
                f"got {self.render_mode!r}"
            )
        return list(render_all(self.env, self.num_envs))

    # -- reset and step --------------------------------------------------------------------------
    def reset(self) -> np.ndarray | dict[str, np.ndarray]:
        """Reset every env; a seed from :meth:`seed` (first slot's) re-seeds the generator."""
        seed = self._seeds[0]
        options = self._options[0] or None
        with torch.no_grad():
            obs, _ = self.env.reset(seed=seed, options=options)
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return to_numpy(obs)

    def step_async(self, actions: np.ndarray) -> None:
        """Queue normalized actions ``(num_envs, act_dim)`` for :meth:`step_wait`."""
        self._actions = torch.as_tensor(np.asarray(actions, dtype=np.float32), device=self.device)

    def step_wait(self) -> tuple[Any, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """Step the batched env; see the module docstring for the returned ``infos``."""
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async(actions)")
        with torch.no_grad():
            obs, reward, terminated, truncated, info = self.env.step(self._actions)
        self._actions = None
        # One host transfer for every per-env scalar.
        packed = torch.stack(
            [
                reward.to(torch.float32),
                terminated.to(torch.float32),
                truncated.to(torch.float32),
                info["episode_stats"]["success"].to(torch.float32),
            ]
        ).cpu()
        rew, term, trunc, success = packed.numpy()
        term, trunc = term > 0.5, trunc > 0.5
        dones = term | trunc
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        done_idx = np.flatnonzero(dones)
        if done_idx.size:
            final = to_numpy(info["final_obs"])
            for i in done_idx:
                infos[i] = {
                    "terminal_observation": numpy_row(final, i),
                    "TimeLimit.truncated": bool(trunc[i] and not term[i]),
                    "is_success": bool(success[i] > 0.5),
                }
        return to_numpy(obs), rew.copy(), dones, infos


class Sb3VecEnv(VecMonitor):
    """An SB3 ``VecEnv`` over a batched torch vector env: SB3's ``VecMonitor`` over its slots.

    Args:
        env: a ``gym.make_vec("DiffAero/...", num_envs=N, device=...)`` env (see
            :class:`Sb3SlotsVecEnv`).
        filename: ``VecMonitor``'s optional CSV log of the episodes.
        info_keywords: info keys ``VecMonitor`` copies into each episode record.

    The ``num_envs`` SB3 slots are the rows of one batched env; attributes not found here
    (``env``, ``device``, ``get_attr`` and the other plumbing) are the slots adapter's.

    Example::

        vec = gym.make_vec("DiffAero/PositionControl-v0", num_envs=256, rewards={"preset": "rl"})
        PPO("MlpPolicy", VecNormalize(Sb3VecEnv(vec))).learn(1_000_000)

    """

    def __init__(
        self, env: Any, filename: str | None = None, info_keywords: tuple[str, ...] = ()
    ) -> None:
        super().__init__(Sb3SlotsVecEnv(env), filename=filename, info_keywords=info_keywords)


def render_all(env: Any, num_envs: int) -> tuple[np.ndarray, ...]:
    """The vector env's ``render()`` with every world drawn (not only its first ``render_envs``)."""
    if getattr(env, "render_envs", num_envs) >= num_envs:
        return tuple(env.render())
    own = vars(env).get("render_envs")  # an instance override, restored afterwards
    env.render_envs = num_envs
    try:
        return tuple(env.render())
    finally:
        if own is None:
            del env.render_envs  # back to the class default
        else:
            env.render_envs = own
