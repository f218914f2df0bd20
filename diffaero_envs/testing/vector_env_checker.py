"""A conformance checker for batched torch ``VectorEnv`` s (DESIGN.md section 4).

Gymnasium ships ``check_env`` for single envs only; this module checks the contract of the
batched, torch-native vector envs of this package (and of user tasks built on it):

* spaces vs returned values: shapes, dtypes, devices and bounds of the observation, the reward
  ``[N]`` float (``[N, A]`` per agent for an env with ``multi_agent = True``; episode returns
  are then team sums), ``terminated``/``truncated`` ``[N]`` bool and never both true;
* ``metadata["autoreset_mode"]`` is an :class:`~gymnasium.vector.AutoresetMode`;
* autoreset semantics (same-step: ``info["_final_obs"]`` equals ``terminated | truncated``,
  ``info["final_obs"]`` differs from the returned observation for reset rows and equals it for
  the others, episode statistics and step counters restart; disabled: nothing resets by itself
  and ``reset(options={"reset_mask": m})`` resets only the masked rows);
* seeding (equal seeds give equal trajectories under equal actions, a different seed differs);
* no reused buffers (tensors returned by consecutive calls never share storage);
* detach behaviour (``obs`` and ``info["state"]`` are detached unless ``obs_with_grad``, a
  ``"perception"`` entry always, ``info["diff_reward"]`` carries a graph to earlier actions,
  ``env.detach()`` cuts it).

Every violation raises ``AssertionError`` with a message that names the check and the value.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from torch import Tensor

__all__ = ["check_vector_env"]

PERCEPTION = "['perception']"  # leaf name of a Dict observation's sensor image (_leaves)


def check_vector_env(
    env: Any,
    seed: int = 0,
    steps: int = 32,
    *,
    obs_with_grad: bool | None = None,
    check_gradients: bool = True,
) -> None:
    """Check that a batched torch vector env keeps the env contract of DESIGN.md section 4.

    The env is reset and stepped with seeded random actions uniform in the action space; it is
    left in an arbitrary state (call ``reset`` afterwards). If no episode ends within ``steps``
    random steps, the autoreset checks run on a copy of the env rebuilt from ``env.spec`` with
    ``max_episode_steps = max(1, steps // 4)`` (so a registered id needs nothing else); an env
    without a spec must then end episodes within ``steps`` steps by itself.

    Args:
        env: a ``gymnasium.vector.VectorEnv`` returning torch tensors, e.g.
            ``gym.make_vec("DiffAero/PositionControl-v0", num_envs=8)``.
        seed: seed of the env resets and of the random actions.
        steps: number of random steps of each rollout (at least 2).
        obs_with_grad: whether the returned observations carry the graph; ``None`` reads the
            env's ``obs_with_grad`` config option (``False`` if it has none).
        check_gradients: run the gradient and ``detach()`` checks (needs ``info["diff_reward"]``
            and an ``env.detach()`` method).

    Raises:
        AssertionError: on the first violation of the contract, with a message naming it.
        ValueError: for invalid arguments (``steps < 2``).

    """
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 2:
        raise ValueError(f"steps must be an integer >= 2, got {steps!r}")
    if obs_with_grad is None:
        obs_with_grad = _config_flag(env, "obs_with_grad")
    device = _env_device(env)
    mode = _check_metadata(env)
    _check_spaces(env)
    _check_reset(env, seed, device, obs_with_grad)
    saw_done = _check_rollout(env, seed, steps, device, mode, obs_with_grad)
    if not saw_done:
        short = _short_episode_env(env, steps)
        try:
            if not _check_rollout(short, seed, steps, device, mode, obs_with_grad):
                raise AssertionError(
                    f"no episode ended within {steps} steps even with max_episode_steps="
                    f"{max(1, steps // 4)}: the env ignores its time limit"
                )
        finally:
            short.close()
    _check_seeding(env, seed, steps)
    if check_gradients:
        _check_gradients(env, seed, obs_with_grad)


# ----------------------------------------------------------------------------------------------
# metadata, spaces, reset
# ----------------------------------------------------------------------------------------------
def _check_metadata(env: Any) -> AutoresetMode:
    metadata = getattr(env, "metadata", None)
    _require(isinstance(metadata, dict), f"env.metadata must be a dict, got {metadata!r}")
    mode = metadata.get("autoreset_mode")
    _require(
        isinstance(mode, AutoresetMode),
        f'metadata["autoreset_mode"] must be a gymnasium.vector.AutoresetMode, got {mode!r}',
    )
    attr = getattr(env, "autoreset_mode", mode)
    _require(
        attr == mode,
        f'env.autoreset_mode ({attr!r}) differs from metadata["autoreset_mode"] ({mode!r})',
    )
    return mode


def _check_spaces(env: Any) -> None:
    n = getattr(env, "num_envs", None)
    _require(
        isinstance(n, int) and not isinstance(n, bool) and n >= 1,
        f"env.num_envs must be a positive int, got {n!r}",
    )
    for name in ("single_observation_space", "single_action_space"):
        _require(isinstance(getattr(env, name, None), spaces.Space), f"env.{name} is not a Space")
    _require(
        isinstance(env.single_action_space, spaces.Box),
        f"single_action_space must be a Box, got {env.single_action_space}",
    )
    for single, batched in (
        ("single_observation_space", "observation_space"),
        ("single_action_space", "action_space"),
        ("single_state_space", "state_space"),
    ):
        if not hasattr(env, single) and single == "single_state_space":
            continue
        expected = gym.vector.utils.batch_space(getattr(env, single), n)
        _require(
            getattr(env, batched, None) == expected,
            f"env.{batched} ({getattr(env, batched, None)}) is not "
            f"batch_space(env.{single}, {n}) ({expected})",
        )
    for name, box in _space_leaves(env.single_observation_space):
        _require(
            bool(np.all(np.isfinite(box.low)) and np.all(np.isfinite(box.high))),
            f"observation space {name or 'obs'} has non-finite bounds",
        )


def _check_reset(env: Any, seed: int, device: torch.device, obs_with_grad: bool) -> None:
    out = env.reset(seed=seed)
    _require(
        isinstance(out, tuple) and len(out) == 2,
        f"reset() must return (obs, info), got {type(out).__name__}",
    )
    obs, info = out
    _require(isinstance(info, dict), f"reset() info must be a dict, got {type(info).__name__}")
    _check_obs(env, obs, device, "reset() obs")
    for name, x in _leaves(obs):
        _require(not x.requires_grad, f"reset() obs{name} requires grad; reset obs is detached")
    if "state" in info:
        _check_state(env, info["state"], device, "reset() info['state']")
        _require(not info["state"].requires_grad, "reset() info['state'] requires grad")
    out2 = env.reset(seed=seed)
    _check_not_shared(out, out2, "reset()", "reset()")


# ----------------------------------------------------------------------------------------------
# rollouts: per-step structure, autoreset, buffers
# ----------------------------------------------------------------------------------------------
def _check_rollout(
    env: Any, seed: int, steps: int, device: torch.device, mode: AutoresetMode, obs_with_grad: bool
) -> bool:
    """Random rollout with the per-step checks; returns whether any episode ended."""
    n = env.num_envs
    gen = torch.Generator().manual_seed(seed)
    prev = env.reset(seed=seed)
    prev_obs = prev[0]
    count = torch.zeros(n, dtype=torch.long, device=device)
    ret = torch.zeros(n, dtype=torch.float64, device=device)
    prev_done = torch.zeros(n, dtype=torch.bool, device=device)
    limit = getattr(env, "max_episode_steps", None)
    saw_done = False
    with torch.no_grad():
        for t in range(steps):
            out = env.step(_random_action(env, gen, device))
            where = f"step {t + 1}"
            obs, reward, terminated, truncated, info = _check_step(env, out, device, where)
            done = terminated | truncated
            count = count + 1
            ret = ret + reward.to(torch.float64).reshape(n, -1).sum(-1)  # team sum
            if mode is AutoresetMode.SAME_STEP:
                _check_same_step(env, obs, info, done, count, ret, device, where)
                if isinstance(limit, int):
                    over = count >= limit
                    _require(
                        bool((~over | done).all()),
                        f"{where}: envs {_rows(over & ~done)} reached max_episode_steps={limit} "
                        f"without ending their episode (the step counter does not restart?)",
                    )
                count = torch.where(done, 0, count)
                ret = torch.where(done, 0.0, ret)
            elif mode is AutoresetMode.DISABLED:
                if "final_obs" in info:
                    _require(
                        _tree_equal(info["final_obs"], obs),
                        f"{where}: with autoreset disabled final_obs must equal the returned obs",
                    )
            elif mode is AutoresetMode.NEXT_STEP:
                _require(
                    bool((~prev_done | ~done).all()) and bool((reward[prev_done] == 0).all()),
                    f"{where}: next-step autoreset must give reward 0 and no termination for "
                    f"envs {_rows(prev_done)} that finished in the previous step",
                )
            if "reset_mask" in info and mode is AutoresetMode.SAME_STEP:
                _require(
                    torch.equal(info["reset_mask"], done),
                    f"{where}: info['reset_mask'] differs from terminated | truncated",
                )
            _check_not_shared(prev, out, f"step {t}", where)
            saw_done = saw_done or bool(done.any())
            prev_done, prev, prev_obs = done, out, obs
        if mode is AutoresetMode.DISABLED:
            _check_masked_reset(env, prev_obs, device)
    return saw_done


def _check_step(env: Any, out: Any, device: torch.device, where: str) -> tuple:
    n = env.num_envs
    _require(
        isinstance(out, tuple) and len(out) == 5,
        f"{where}: step() must return (obs, reward, terminated, truncated, info)",
    )
    obs, reward, terminated, truncated, info = out
    _check_obs(env, obs, device, f"{where} obs")
    _check_tensor(reward, _reward_shape(env), None, device, f"{where} reward")
    _require(
        reward.is_floating_point(), f"{where}: reward must be floating point, got {reward.dtype}"
    )
    _require(bool(torch.isfinite(reward).all()), f"{where}: reward has non-finite values")
    _require(not reward.requires_grad, f"{where}: reward requires grad; it must be detached")
    for name, flag in (("terminated", terminated), ("truncated", truncated)):
        _check_tensor(flag, (n,), torch.bool, device, f"{where} {name}")
    both = terminated & truncated
    _require(not bool(both.any()), f"{where}: envs {_rows(both)} are both terminated and truncated")
    _require(isinstance(info, dict), f"{where}: info must be a dict, got {type(info).__name__}")
    if "state" in info:
        _check_state(env, info["state"], device, f"{where} info['state']")
    if "diff_reward" in info:
        _check_tensor(
            info["diff_reward"], reward.shape, reward.dtype, device, f"{where} diff_reward"
        )
    return obs, reward, terminated, truncated, info


def _check_same_step(
    env: Any,
    obs: Any,
    info: dict,
    done: Tensor,
    count: Tensor,
    ret: Tensor,
    device: torch.device,
    where: str,
) -> None:
    for key in ("final_obs", "_final_obs"):
        _require(key in info, f"{where}: same-step autoreset needs info[{key!r}]")
    mask = info["_final_obs"]
    _check_tensor(mask, done.shape, torch.bool, device, f"{where} info['_final_obs']")
    _require(
        torch.equal(mask, done),
        f"{where}: info['_final_obs'] {_rows(mask)} differs from terminated | truncated "
        f"{_rows(done)}",
    )
    final_obs = info["final_obs"]
    _check_obs(env, final_obs, device, f"{where} final_obs")
    if "final_state" in info:
        _check_state(env, info["final_state"], device, f"{where} info['final_state']")
    same = _row_equal(final_obs, obs)
    _require(
        bool(same[~done].all()),
        f"{where}: final_obs differs from obs for envs {_rows(~done & ~same)} that did not reset",
    )
    _require(
        not bool(same[done].any()),
        f"{where}: envs {_rows(done & same)} reset but the returned obs equals final_obs "
        f"(the new episode must start from a new observation)",
    )
    episode = info.get("episode_stats")
    if isinstance(episode, dict):
        emask = info.get("_episode_stats", done)
        _require(
            torch.equal(emask, done), f"{where}: info['_episode_stats'] differs from the done mask"
        )
        if "length" in episode:
            length = episode["length"].to(device)
            bad = done & (length.to(torch.long) != count)
            _require(
                not bool(bad.any()),
                f"{where}: episode length of envs {_rows(bad)} is {length[bad].tolist()}, "
                f"expected {count[bad].tolist()} steps since their last reset",
            )
        if "return" in episode:
            value = episode["return"].to(torch.float64)
            tol = 1e-4 * (1.0 + ret.abs())
            bad = done & ((value - ret).abs() > tol)
            _require(
                not bool(bad.any()),
                f"{where}: episode return of envs {_rows(bad)} is {value[bad].tolist()}, "
                f"expected the sum of their rewards {ret[bad].tolist()}",
            )


def _check_masked_reset(env: Any, last_obs: Any, device: torch.device) -> None:
    """Autoreset disabled: ``reset(options={"reset_mask": m})`` resets only the rows of ``m``."""
    n = env.num_envs
    for kind in ("numpy", "torch"):
        mask_np = (np.arange(n) % 2 == 0) if kind == "numpy" else (np.arange(n) % 2 == 1)
        if not mask_np.any():
            mask_np[0] = True
        mask = mask_np if kind == "numpy" else torch.as_tensor(mask_np, device=device)
        obs, _ = env.reset(options={"reset_mask": mask})
        _check_obs(env, obs, device, f"reset(reset_mask={kind} mask) obs")
        keep = torch.as_tensor(~mask_np, device=device)
        same = _row_equal(obs, last_obs)
        _require(
            bool(same[keep].all()),
            f"reset with a {kind} reset_mask changed envs {_rows(keep & ~same)} outside the mask",
        )
        _require(
            not bool(same[~keep].any()),
            f"reset with a {kind} reset_mask did not change envs {_rows(~keep & same)} in the mask",
        )
        last_obs = obs


def _short_episode_env(env: Any, steps: int) -> Any:
    spec = getattr(env, "spec", None)
    if spec is None or spec.vector_entry_point is None:
        raise AssertionError(
            f"no episode ended within {steps} random steps, so autoreset could not be checked, "
            f"and the env has no spec with a vector_entry_point to rebuild it with a shorter "
            f"max_episode_steps; pass an env whose episodes end within `steps` steps"
        )
    skip = ("num_envs", "vectorization_mode", "max_episode_steps")
    kwargs = {k: v for k, v in spec.kwargs.items() if k not in skip}
    return gym.make_vec(
        spec.id,
        num_envs=env.num_envs,
        vectorization_mode="vector_entry_point",
        max_episode_steps=max(1, steps // 4),
        **kwargs,
    )


# ----------------------------------------------------------------------------------------------
# seeding and gradients
# ----------------------------------------------------------------------------------------------
def _check_seeding(env: Any, seed: int, steps: int) -> None:
    device = _env_device(env)
    horizon = min(steps, 16)

    def rollout(s: int) -> list[Tensor]:
        gen = torch.Generator().manual_seed(seed + 1)
        obs, info = env.reset(seed=s)
        out = [x.clone() for _, x in _leaves(obs)]
        for _ in range(horizon):
            obs, reward, terminated, truncated, info = env.step(_random_action(env, gen, device))
            out += [x.detach().clone() for _, x in _leaves(obs)]
            out += [reward.clone(), terminated.clone(), truncated.clone()]
            if "state" in info:
                out.append(info["state"].detach().clone())
        return out

    with torch.no_grad():
        first, again, other = rollout(seed), rollout(seed), rollout(seed + 1)
    for i, (a, b) in enumerate(zip(first, again, strict=True)):
        _require(
            torch.equal(a, b),
            f"two resets with seed={seed} and equal actions gave different trajectories "
            f"(first difference in returned tensor #{i}); reset(seed=...) must seed every "
            f"random draw of the env",
        )
    _require(
        any(not torch.equal(a, b) for a, b in zip(first, other, strict=True)),
        f"seeds {seed} and {seed + 1} gave identical trajectories; the seed is ignored",
    )


def _check_gradients(env: Any, seed: int, obs_with_grad: bool) -> None:
    device = _env_device(env)
    _require(callable(getattr(env, "detach", None)), "env has no detach() method")
    gen = torch.Generator().manual_seed(seed + 2)
    env.reset(seed=seed)

    def grad_action() -> Tensor:
        return _random_action(env, gen, device).requires_grad_(True)

    with torch.enable_grad():
        a0 = grad_action()
        obs, reward, terminated, truncated, info = env.step(a0)
        _require("diff_reward" in info, "info has no 'diff_reward'")
        _require(
            info["diff_reward"].requires_grad,
            "info['diff_reward'] does not require grad under an action that requires grad",
        )
        for name, x in _leaves(obs):
            # Rendered perception is never differentiable (SPEC.md 5.2, 7.3): detached even
            # with obs_with_grad; every other leaf carries the graph exactly when asked to.
            expected = obs_with_grad and not name.endswith(PERCEPTION)
            _require(
                x.requires_grad == expected,
                f"step obs{name}.requires_grad is {x.requires_grad}, expected {expected} "
                f"(obs_with_grad={obs_with_grad})",
            )
        if "state" in info:
            _require(not info["state"].requires_grad, "info['state'] requires grad")
        _require(not reward.requires_grad, "reward requires grad")
        done0 = terminated | truncated

        a1 = grad_action()
        info1 = env.step(a1)[4]
        for key in ("final_obs", "final_state"):  # after two steps: some model lags may delay
            if key in info1:  # the effect of an action on the state by one step (Euler)
                _require(
                    any(x.requires_grad for _, x in _leaves(info1[key])),
                    f"info[{key!r}] carries no graph under actions that require grad",
                )
        (g,) = torch.autograd.grad(
            info1["diff_reward"].sum(), a0, retain_graph=True, allow_unused=True
        )
        g = torch.zeros_like(a0) if g is None else g
        rows = g.reshape(g.shape[0], -1)
        _require(bool(torch.isfinite(rows).all()), "d diff_reward / d earlier action is not finite")
        _require(
            not bool((rows[done0] != 0).any()),
            f"envs {_rows(done0)} reset after the first step, yet their next diff_reward has a "
            f"gradient to the pre-reset action",
        )
        if bool((~done0).any()):
            _require(
                bool((rows[~done0] != 0).any()),
                "diff_reward has no gradient to the previous step's action: the graph does not "
                "run through the dynamics",
            )

        env.detach()
        a2 = grad_action()
        info2 = env.step(a2)[4]
        outputs = [info2["diff_reward"].sum()]
        for key in ("final_obs", "final_state"):
            if key in info2:
                outputs += [x.sum() for _, x in _leaves(info2[key]) if x.requires_grad]
        for i, out in enumerate(outputs):
            grads = torch.autograd.grad(out, [a0, a1, a2], retain_graph=True, allow_unused=True)
            for name, gi in (("first", grads[0]), ("second", grads[1])):
                _require(
                    gi is None or not bool((gi != 0).any()),
                    f"after env.detach() output #{i} of a new step still has a gradient to the "
                    f"{name} (pre-detach) action",
                )
            _require(i > 0 or grads[2] is not None, "diff_reward has no path to its own action")

    with torch.no_grad():
        info = env.step(_random_action(env, gen, device))[4]
        _require(
            not info["diff_reward"].requires_grad,
            "info['diff_reward'] requires grad under torch.no_grad()",
        )
    env.detach()


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
def _require(condition: bool, message: str) -> None:
    if not condition:
        raise AssertionError(f"check_vector_env: {message}")


def _config_flag(env: Any, name: str) -> bool:
    unwrapped = getattr(env, "unwrapped", env)
    config = getattr(getattr(unwrapped, "core", None), "config", None)
    return bool(getattr(config, name, getattr(unwrapped, name, False)))


def _reward_shape(env: Any) -> tuple[int, ...]:
    """``(N,)``, or ``(N, A)`` for a multi-agent env (per-agent rewards)."""
    if getattr(env, "multi_agent", False):
        return (env.num_envs, int(env.n_agents))
    return (env.num_envs,)


def _env_device(env: Any) -> torch.device:
    device = getattr(env, "device", None)
    if device is None:
        device = getattr(getattr(getattr(env, "unwrapped", env), "core", None), "device", "cpu")
    return torch.device(device)


def _same_device(a: torch.device, b: torch.device) -> bool:
    if a.type != b.type:
        return False
    if a.index is None or b.index is None:
        current = torch.cuda.current_device() if a.type == "cuda" else 0
        return (current if a.index is None else a.index) == (
            current if b.index is None else b.index
        )
    return a.index == b.index


def _random_action(env: Any, gen: torch.Generator, device: torch.device) -> Tensor:
    space = env.action_space
    low = torch.as_tensor(np.broadcast_to(space.low, space.shape).copy())
    high = torch.as_tensor(np.broadcast_to(space.high, space.shape).copy())
    u = torch.rand(space.shape, generator=gen, dtype=low.dtype)
    return (low + (high - low) * u).to(device)


def _leaves(x: Any, prefix: str = "") -> Iterator[tuple[str, Tensor]]:
    """(name, tensor) pairs of a tensor or a nested dict of tensors."""
    if isinstance(x, dict):
        for key in sorted(x, key=str):
            yield from _leaves(x[key], f"{prefix}[{key!r}]")
    elif isinstance(x, Tensor):
        yield prefix, x


def _space_leaves(space: spaces.Space, prefix: str = "") -> Iterator[tuple[str, spaces.Box]]:
    if isinstance(space, spaces.Dict):
        for key in sorted(space.spaces, key=str):
            yield from _space_leaves(space.spaces[key], f"{prefix}[{key!r}]")
    elif isinstance(space, spaces.Box):
        yield prefix, space
    else:
        raise AssertionError(
            f"check_vector_env: observation space {prefix or 'obs'} is {type(space).__name__}; "
            f"only Box and Dict of Box are supported"
        )


def _torch_dtype(np_dtype: np.dtype) -> torch.dtype:
    return torch.from_numpy(np.zeros(0, dtype=np_dtype)).dtype


def _check_tensor(
    x: Any, shape: tuple, dtype: torch.dtype | None, device: torch.device, what: str
) -> None:
    _require(isinstance(x, Tensor), f"{what} must be a torch.Tensor, got {type(x).__name__}")
    _require(tuple(x.shape) == tuple(shape), f"{what} has shape {tuple(x.shape)}, expected {shape}")
    _require(dtype is None or x.dtype == dtype, f"{what} has dtype {x.dtype}, expected {dtype}")
    _require(_same_device(x.device, device), f"{what} is on device {x.device}, expected {device}")


def _check_box(x: Tensor, box: spaces.Box, device: torch.device, what: str) -> None:
    _check_tensor(x, box.shape, _torch_dtype(box.dtype), device, what)
    low = torch.as_tensor(box.low, device=x.device).to(x.dtype)
    high = torch.as_tensor(box.high, device=x.device).to(x.dtype)
    inside = (x.detach() >= low) & (x.detach() <= high)  # False for NaN
    if not bool(inside.all()):
        bad = (~inside).nonzero()[0].tolist()
        raise AssertionError(
            f"check_vector_env: {what} is outside its space at index {tuple(bad)}: value "
            f"{x[tuple(bad)].item()!r}, bounds [{box.low[tuple(bad)]}, {box.high[tuple(bad)]}]"
        )


def _check_obs(env: Any, obs: Any, device: torch.device, what: str) -> None:
    space = env.observation_space
    if isinstance(space, spaces.Dict):
        _require(isinstance(obs, dict), f"{what} must be a dict for a Dict observation space")
        _require(
            set(obs) == set(space.spaces),
            f"{what} has keys {sorted(obs)}, expected {sorted(space.spaces)}",
        )
    for (name, box), (_, x) in zip(_space_leaves(space), _leaves(obs), strict=True):
        _check_box(x, box, device, f"{what}{name}")


def _check_state(env: Any, state: Any, device: torch.device, what: str) -> None:
    space = getattr(env, "state_space", None)
    if isinstance(space, spaces.Box):
        _check_box(state, space, device, what)
    else:
        _check_tensor(state, (env.num_envs, *state.shape[1:]), None, device, what)


def _row_equal(a: Any, b: Any) -> Tensor:
    """Per-env bool: every leaf of ``a`` equals the one of ``b`` in that row."""
    result = None
    for (_, x), (_, y) in zip(_leaves(a), _leaves(b), strict=True):
        eq = (x.detach() == y.detach()).reshape(x.shape[0], -1).all(-1)
        result = eq if result is None else result & eq
    return result


def _tree_equal(a: Any, b: Any) -> bool:
    return all(
        torch.equal(x.detach(), y.detach())
        for (_, x), (_, y) in zip(_leaves(a), _leaves(b), strict=True)
    )


def _all_tensors(x: Any, prefix: str = "") -> Iterator[tuple[str, Tensor]]:
    if isinstance(x, Tensor):
        yield prefix, x
    elif isinstance(x, dict):
        for key, value in x.items():
            yield from _all_tensors(value, f"{prefix}[{key!r}]")
    elif isinstance(x, (tuple, list)):
        for i, value in enumerate(x):
            yield from _all_tensors(value, f"{prefix}[{i}]")


def _check_not_shared(first: Any, second: Any, first_name: str, second_name: str) -> None:
    """No tensor returned by ``second`` shares storage with one returned by ``first``.

    ``first`` is still referenced here, so the allocator cannot have recycled its memory: a
    shared pointer means the env handed out a view of a persistent buffer.
    """
    owners: dict[int, str] = {}
    for name, x in _all_tensors(first):
        if x.numel() > 0 and x.device.type != "meta":
            owners.setdefault(x.untyped_storage().data_ptr(), name)
    for name, x in _all_tensors(second):
        if x.numel() == 0 or x.device.type == "meta":
            continue
        ptr = x.untyped_storage().data_ptr()
        if ptr in owners:
            raise AssertionError(
                f"check_vector_env: {second_name} output{name} shares its storage with "
                f"{first_name} output{owners[ptr]}; return fresh tensors (clone persistent "
                f"buffers), since callers keep earlier results"
            )


def _rows(mask: Tensor) -> list[int]:
    with contextlib.suppress(RuntimeError):
        return mask.nonzero().flatten().tolist()
    return []
