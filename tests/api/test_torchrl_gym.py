"""TorchRL's own Gym wrappers over the registered ids: ``GymEnv(id)`` and ``GymWrapper(make_vec)``.

``GymEnv`` passes ``frameskip`` to ``gym.make``; the env refuses it with the ``TypeError`` TorchRL
looks for, so TorchRL repeats the action in its wrapper (``frame_skip=k``). ``GymWrapper`` over
the vector env uses ``AutoresetMode.DISABLED`` (TorchRL's preferred mode: it passes
``reset_mask`` itself). ``PettingZooWrapper`` takes the one-world multi-agent env.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from adapter_helpers import ENV_ID, SHORT, make_vec
from gymnasium.vector import AutoresetMode

import diffaero_envs

pytest.importorskip("torchrl")

from torchrl.envs import GymEnv, GymWrapper, PettingZooWrapper  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

KW = {**SHORT, "dynamics": "pmc"}


def test_gym_env_by_id_with_torchrl_frame_skip() -> None:
    env = GymEnv(ENV_ID, **KW)
    check_env_specs(env, seed=0)
    assert env.rollout(10, break_when_any_done=False).batch_size == torch.Size([10])

    skip = GymEnv(ENV_ID, frame_skip=2, **KW)
    assert skip.wrapper_frame_skip == 2  # TorchRL skips frames, the env does not
    skip.set_seed(0)
    td = skip.reset()
    raw = gym.make(ENV_ID, **KW)
    raw.reset(seed=0)  # what set_seed(0) does, then the plain reset
    raw.reset()
    action = np.full(3, 0.3, dtype=np.float32)
    td = skip.step(td.set("action", torch.as_tensor(action)))
    total = sum(raw.step(action)[1] for _ in range(2))  # two env steps, rewards summed
    assert float(td["next", "reward"]) == pytest.approx(total, rel=1e-5)


def test_gym_wrapper_over_the_disabled_vector_env() -> None:
    vec = make_vec(4, autoreset_mode=AutoresetMode.DISABLED, **{**SHORT, "seed": 2})
    env = GymWrapper(vec)
    assert env.batch_size == torch.Size([4])
    check_env_specs(env, seed=0)
    td = env.rollout(20, break_when_any_done=False)
    done = td["next", "done"].squeeze(-1)
    assert (done.any(0) & ~done.all(0)).any(), "expected partial resets"
    now, nxt = td["next", "observation"][:, :-1], td["observation"][:, 1:]
    carried = ~done[:, :-1]
    torch.testing.assert_close(nxt[carried], now[carried])  # unfinished envs continue
    assert not torch.allclose(nxt[~carried], now[~carried])  # finished ones restart


def test_pettingzoo_wrapper_over_the_one_world_parallel_env() -> None:
    kw = {**KW, "half_size": 2.0}
    pz = diffaero_envs.parallel_env("DiffAero/MultiAgentPositionControl-v0", n_agents=2, **kw)
    env = PettingZooWrapper(pz, return_state=True)
    assert env.group_map == {"drone": ["drone_0", "drone_1"]}  # TorchRL groups by name prefix
    check_env_specs(env, seed=0)
    td = env.rollout(12, break_when_any_done=False)
    assert td["next", "drone", "reward"].shape == (12, 2, 1)
    assert td["state"].shape[-1] == pz.state_space.shape[0]
