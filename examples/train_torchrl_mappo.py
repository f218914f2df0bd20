"""Train multi-agent PositionControl with TorchRL MAPPO through ``diffaero_envs.wrappers.torchrl``.

The batched PettingZoo env (``diffaero_envs.parallel_env(..., num_envs=N)``) becomes a native
multi-agent TorchRL ``EnvBase``: the group ``"agents"`` holds observations, actions and rewards,
the global ``"state"`` is at the root. MAPPO as in TorchRL's multi-agent PPO tutorial: one
``TanhNormal`` actor shared by all drones (``MultiAgentMLP``, decentralized), a centralized
critic giving one value per agent, GAE and ``ClipPPOLoss`` on the agent group. Two choices
make the 4-agent task learnable (issue 6, each measured by leaving it out, README): the actor
sees its observation in its own yaw frame, the frame the point-mass action is read in
(:func:`yaw_frame`; from the world-frame observation it would have to learn that rotation from
q), and the critic of agent i sees agent i's actor input and the global state
(:class:`AgentStateCritic`); the task's ``"rl"`` reward fading near other agents (SPEC.md 7.5)
then lowers the collision rate. The advantages, recomputed before every epoch (once per batch
learned much slower here), call the critic directly (:func:`direct_gae`). TensorBoard logs and
the checkpoint go to ``--logdir``; the success rate (share of worlds whose first episode ends
in success) of the untrained and trained policy is printed at the end.
Needs ``pip install "diffaero-envs[torchrl]" tensorboard tqdm``.

    python examples/train_torchrl_mappo.py --n-agents 4 --total-steps 20000000
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402  (examples/_common.py, next to this script)
    MULTI_AGENT_ID,
    TrainClock,
    base_parser,
    env_kwargs,
    evaluate,
    exit_code,
    report,
    setup,
    torchrl_ppo_parts,
    torchrl_ppo_update,
)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line options (every one has a default)."""
    p = base_parser(
        __doc__,
        logdir="runs/torchrl_mappo",
        lr=1e-3,
        eval_every="batches",
        eval_envs=128,
        multi_agent=True,
    )
    p.add_argument("--total-steps", type=int, default=20_000_000, help="world steps to train")
    p.add_argument("--num-envs", type=int, default=512, help="worlds")
    p.add_argument("--steps-per-env", type=int, default=32, help="rollout length per batch")
    p.add_argument("--hidden", type=int, default=128)
    p.add_argument("--epochs", type=int, default=5)
    p.add_argument("--minibatches", type=int, default=4)
    p.add_argument("--lmbda", type=float, default=0.95)
    p.add_argument("--entropy-coef", type=float, default=0.0)
    p.add_argument("--reward-scale", type=float, default=0.1, help="training reward factor")
    p.add_argument(
        "--actor-frame",
        default="yaw",
        choices=["yaw", "world"],
        help="frame of the observation vectors the actor sees (yaw: the action frame)",
    )
    p.add_argument(
        "--critic-input",
        default="obs+state",
        choices=["obs+state", "state"],
        help="per agent: its actor input and the global state, or the global state only",
    )
    return p.parse_args(argv)


def yaw_frame(obs: torch.Tensor, n_agents: int) -> torch.Tensor:
    """The observation ``[..., 12 n + 1 (+ A)]`` with every 3-vector in the agent's yaw frame.

    The multi-agent observation is in the world frame (SPEC.md 7.5), but the point-mass action
    is a thrust acceleration in the drone's yaw frame (``point_mass={"action_frame": "local"}``,
    yaw following ``vel_ema``): with world-frame inputs the actor would have to learn that
    rotation from q.
    ``Rz(ψ)ᵀ`` (ψ the yaw of the observed q) is applied to the target velocities, own velocity,
    relative positions and velocities and target offsets, so the inputs are in the frame the
    action is read in, as in single-agent Position Control (``obs_frame="local"``).
    """
    n = n_agents
    w, x, y, z = obs[..., 3 * n : 3 * n + 4].unbind(-1)
    yaw = torch.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    c, s = torch.cos(yaw).unsqueeze(-1), torch.sin(yaw).unsqueeze(-1)

    def rotate(block: torch.Tensor) -> torch.Tensor:
        v = block.unflatten(-1, (-1, 3))
        vx, vy, vz = v.unbind(-1)
        return torch.stack([c * vx + s * vy, c * vy - s * vx, vz], dim=-1).flatten(-2)

    head, quat = obs[..., : 3 * n], obs[..., 3 * n : 3 * n + 4]
    body, rest = obs[..., 3 * n + 4 : 12 * n + 1], obs[..., 12 * n + 1 :]
    return torch.cat([rotate(head), quat, rotate(body), rest], dim=-1)


class WithOwnBlocks(nn.Module):
    """Prepends agent i's own target velocity and target offset, appends its one-hot index.

    The observation lists every agent's target velocity (first ``3n`` values) and every target
    relative to the observer (last ``3n``) in agent order without marking the observer's entry;
    a shared actor would otherwise have to work out which entry is its own. ``[..., A, D + 6 + A]``.
    """

    def __init__(self, n_agents: int) -> None:
        super().__init__()
        self.n = n_agents
        self.register_buffer("eye", torch.eye(n_agents))
        self.register_buffer("idx", torch.arange(n_agents))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``[own target_vel, own p* − p, obs, e_i]`` per agent i."""
        n, i = self.n, self.idx
        own_tvel = obs[..., : 3 * n].unflatten(-1, (n, 3))[..., i, i, :]
        own_target = obs[..., -3 * n :].unflatten(-1, (n, 3))[..., i, i, :]
        onehot = self.eye.to(obs.dtype).expand(*obs.shape[:-1], -1)
        return torch.cat([own_tvel, own_target, obs, onehot], dim=-1)


class StateCritic(nn.Module):
    """Centralized critic: the global state ``[N, S]`` -> one value per agent ``[N, A, 1]``."""

    def __init__(self, state_dim: int, n_agents: int, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(state_dim, hidden),
            nn.Tanh(),
            nn.Linear(hidden, hidden),
            nn.Tanh(),
            nn.Linear(hidden, n_agents),
        )

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """Per-agent values."""
        return self.net(state).unsqueeze(-1)


def yaw_frame_transform(n_agents: int) -> Any:
    """A TorchRL transform applying :func:`yaw_frame` to ``("agents", "observation")``."""
    from torchrl.envs import Transform

    class YawFrame(Transform):
        def __init__(self) -> None:
            key = ("agents", "observation")
            super().__init__(in_keys=[key], out_keys=[key])

        def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
            return yaw_frame(obs, n_agents)

        def _reset(self, tensordict: Any, tensordict_reset: Any) -> Any:
            return self._call(tensordict_reset)

    return YawFrame()


class AgentStateCritic(nn.Module):
    """Centralized critic with an agent-specific input: ``[own blocks ⊕ obs_i ⊕ e_i, state]``.

    One MLP shared by the agents maps agent i's actor input (:class:`WithOwnBlocks`) and the
    global state to agent i's value ``[N, A, 1]`` (the agent-specific global state of MAPPO).
    """

    def __init__(self, obs_dim: int, state_dim: int, n_agents: int, hidden: int) -> None:
        super().__init__()
        self.own = WithOwnBlocks(n_agents)
        self.net = nn.Sequential(
            nn.Linear(obs_dim + 6 + n_agents + state_dim, hidden),
            nn.Tanh(),
            nn.Linear(hidden, hidden),
            nn.Tanh(),
            nn.Linear(hidden, 1),
        )

    def forward(self, obs: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Per-agent values."""
        x = self.own(obs)
        state = state.unsqueeze(-2).expand(*x.shape[:-1], state.shape[-1])
        return self.net(torch.cat([x, state], dim=-1))


def build(args: argparse.Namespace) -> tuple[Any, Any, Any]:
    """The multi-agent TorchRL env, the shared stochastic actor and the centralized critic."""
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torchrl.envs import Compose, ObservationNorm, TransformedEnv
    from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal

    from diffaero_envs.wrappers.torchrl import make_torchrl_marl_env

    kw = env_kwargs(args)
    device = kw.pop("device")
    base = make_torchrl_marl_env(MULTI_AGENT_ID, args.num_envs, device=device, seed=args.seed, **kw)
    # observations and state standardized with the statistics of a short random rollout
    obs_norm = ObservationNorm(in_keys=[("agents", "observation")], standard_normal=True)
    state_norm = ObservationNorm(in_keys=["state"], standard_normal=True)
    frame = [yaw_frame_transform(args.n_agents)] if args.actor_frame == "yaw" else []
    env = TransformedEnv(base, Compose(*frame, obs_norm, state_norm))
    obs_norm.init_stats(num_iter=64, reduce_dim=(0, 1, 2), cat_dim=1)
    state_norm.init_stats(num_iter=64, reduce_dim=(0, 1), cat_dim=1)
    for norm in (obs_norm, state_norm):  # constant entries (the box bounds) are not blown up
        norm.scale.data.clamp_(min=1e-2)
    obs_dim = env.observation_spec["agents", "observation"].shape[-1]
    act_dim = env.full_action_spec["agents", "action"].shape[-1]
    state_dim = env.observation_spec["state"].shape[-1]
    net = nn.Sequential(
        WithOwnBlocks(args.n_agents).to(args.device),
        MultiAgentMLP(
            obs_dim + 6 + args.n_agents,
            2 * act_dim,
            args.n_agents,
            centralized=False,
            share_params=True,
            depth=2,
            num_cells=args.hidden,
            device=args.device,
        ),
        NormalParamExtractor(),
    )
    actor = ProbabilisticActor(
        TensorDictModule(
            net,
            in_keys=[("agents", "observation")],
            out_keys=[("agents", "loc"), ("agents", "scale")],
        ),
        spec=env.full_action_spec["agents", "action"],
        in_keys=[("agents", "loc"), ("agents", "scale")],
        out_keys=[("agents", "action")],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0},
        return_log_prob=True,
        log_prob_key=("agents", "action_log_prob"),
    )
    if args.critic_input == "state":
        critic_net = StateCritic(state_dim, args.n_agents, args.hidden)
        critic_keys = ["state"]
    else:
        critic_net = AgentStateCritic(obs_dim, state_dim, args.n_agents, args.hidden)
        critic_keys = [("agents", "observation"), "state"]
    critic = TensorDictModule(
        critic_net.to(args.device), in_keys=critic_keys, out_keys=[("agents", "state_value")]
    )
    return env, actor, critic


def direct_gae(estimator: Any, critic: Any) -> Any:
    """GAE as ``estimator`` computes it, with the critic called directly instead of under vmap.

    TorchRL's GAE evaluates the value network on the batch and on its ``"next"`` entries under
    ``torch.vmap``, which on the CPU costs several times two plain calls of the agent-wise
    critic (half the update time); the values are computed here and the estimator (same
    keys, γ and λ, no value network) only does the recursion.
    """
    from torchrl.objectives.value import GAE

    keys = estimator.tensor_keys
    gae = GAE(gamma=estimator.gamma, lmbda=estimator.lmbda, value_network=None)
    gae.set_keys(
        advantage=keys.advantage,
        value_target=keys.value_target,
        value=keys.value,
        reward=keys.reward,
        done=keys.done,
        terminated=keys.terminated,
    )

    def advantage(data: Any) -> Any:
        critic(data)
        critic(data.get("next"))
        return gae(data)

    return advantage


def train(args: argparse.Namespace) -> dict[str, Any]:
    """Train, evaluate before/after (and every ``eval_every`` batches); return the results."""
    from tensordict import TensorDict
    from torch.utils.tensorboard import SummaryWriter
    from torchrl.collectors import Collector
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from torchrl.objectives import ClipPPOLoss, ValueEstimators
    from tqdm import tqdm

    setup(args)
    env, actor, critic = build(args)
    frames = args.num_envs * args.steps_per_env
    collector = Collector(
        env,
        actor,
        frames_per_batch=frames,
        total_frames=-(-args.total_steps // frames) * frames,
        device=args.device,
        auto_register_policy_transforms=False,
    )
    loss_fn = ClipPPOLoss(
        actor, critic, clip_epsilon=0.2, entropy_coeff=args.entropy_coef, loss_critic_type="l2"
    )
    loss_fn.set_keys(
        reward=("agents", "reward"),
        action=("agents", "action"),
        sample_log_prob=("agents", "action_log_prob"),
        value=("agents", "state_value"),
        done=("agents", "done"),
        terminated=("agents", "terminated"),
    )
    loss_fn.make_value_estimator(ValueEstimators.GAE, gamma=args.gamma, lmbda=args.lmbda)
    advantage = direct_gae(loss_fn.value_estimator, critic)
    optim, buffer = torchrl_ppo_parts(loss_fn, frames, args)
    writer = SummaryWriter(args.logdir)
    env_kw = env_kwargs(args)

    def run_eval() -> dict[str, float]:
        def act(obs: torch.Tensor) -> torch.Tensor:
            td = TensorDict(
                {"agents": TensorDict({"observation": obs}, obs.shape[:2])}, obs.shape[:1]
            )
            for transform in list(env.transform)[:-1]:  # all but the state normalization
                td = transform(td)
            return actor(td)["agents", "action"]

        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return evaluate(act, args.eval_envs, 10_000 + args.seed, **env_kw)

    clock = TrainClock(args, run_eval)
    steps = 0
    clock.start()
    bar = tqdm(total=args.total_steps, disable=args.no_progress, unit="step", mininterval=2.0)
    for batch_idx, data in enumerate(collector):
        steps += data.numel()
        shape = data.get_item_shape(("next", "agents", "reward"))
        for key in ("done", "terminated"):  # the agent-level flags GAE expects
            data.set(("next", "agents", key), data.get(("next", key)).unsqueeze(-1).expand(shape))
        # value targets O(1-10): the critic's l2 loss then does not dominate the clipped norm
        data.set(
            ("next", "agents", "reward"), data.get(("next", "agents", "reward")) * args.reward_scale
        )
        torchrl_ppo_update(data, advantage, loss_fn, optim, buffer, args)
        bar.update(data.numel())
        writer.add_scalar("train/reward", data["next", "agents", "reward"].mean().item(), steps)
        if args.eval_every and (batch_idx + 1) % args.eval_every == 0:
            point = clock.evaluate(steps)
            writer.add_scalar("eval/success_rate", point["success_rate"], steps)
            bar.set_postfix(success=f"{point['success_rate']:.2f}")
        if clock.should_stop():
            break
    bar.close()
    collector.shutdown()
    checkpoint = Path(args.logdir) / "checkpoint.pt"
    result = clock.finish("torchrl_mappo", steps, str(checkpoint))
    writer.close()
    torch.save(
        {
            "actor": actor.state_dict(),
            "critic": critic.state_dict(),
            "obs_norm": env.transform.state_dict(),
            "args": vars(args),
        },
        checkpoint,
    )
    return result


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Parse options, train, print the evaluation."""
    result = train(parse_args(argv))
    report(result, unit="world")
    return result


if __name__ == "__main__":
    raise SystemExit(exit_code(main()))
