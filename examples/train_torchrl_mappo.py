"""Train multi-agent PositionControl with TorchRL MAPPO through ``diffaero_envs.wrappers.torchrl``.

The batched PettingZoo env (``diffaero_envs.parallel_env(..., num_envs=N)``) becomes a native
multi-agent TorchRL ``EnvBase``: the group ``"agents"`` holds observations, actions and rewards,
the global ``"state"`` is at the root. MAPPO as in TorchRL's multi-agent PPO tutorial: one
``TanhNormal`` actor shared by all drones (``MultiAgentMLP``, decentralized), a centralized
critic on the root ``"state"`` giving one value per agent, GAE and ``ClipPPOLoss`` on the agent
group. TensorBoard logs and the checkpoint go to ``--logdir``; the success rate (share of worlds
whose first episode ends in success) of the untrained and trained policy is printed at the end.
Needs ``pip install "diffaero-envs[torchrl]" tensorboard tqdm``.

    python examples/train_torchrl_mappo.py --n-agents 4 --total-steps 20000000
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

import diffaero_envs

ENV_ID = "DiffAero/MultiAgentPositionControl-v0"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line options (every one has a default)."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--n-agents", type=int, default=4)
    p.add_argument("--total-steps", type=int, default=20_000_000, help="world steps to train")
    p.add_argument("--time-budget", type=float, default=None, help="stop after this many s")
    p.add_argument("--num-envs", type=int, default=512, help="worlds")
    p.add_argument("--steps-per-env", type=int, default=32, help="rollout length per batch")
    p.add_argument("--hidden", type=int, default=128)
    p.add_argument("--epochs", type=int, default=5)
    p.add_argument("--minibatches", type=int, default=4)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--lmbda", type=float, default=0.95)
    p.add_argument("--entropy-coef", type=float, default=0.0)
    p.add_argument("--dynamics", default="pmc", choices=["pmc", "pmd", "quad", "simple_quad"])
    p.add_argument("--device", default="cpu", help="env and training device")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--eval-envs", type=int, default=128)
    p.add_argument("--eval-every", type=int, default=0, help="evaluate every N batches")
    p.add_argument("--logdir", default="runs/torchrl_mappo")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p.parse_args(argv)


@torch.no_grad()
def evaluate(
    act: Callable[[torch.Tensor], torch.Tensor],
    num_envs: int,
    n_agents: int,
    seed: int,
    **env_kwargs: Any,
) -> dict[str, float]:
    """Success rate, mean team return and length of the first episode of ``num_envs`` worlds.

    ``act`` maps stacked observations ``[N, A, D]`` to actions ``[N, A, act_dim]``.
    """
    env = diffaero_envs.parallel_env(
        ENV_ID, n_agents=n_agents, num_envs=num_envs, seed=seed, **env_kwargs
    )
    obs, _ = env.reset(seed=seed)
    agents = env.possible_agents
    done = torch.zeros(num_envs, dtype=torch.bool, device=env.device)
    success, ret = torch.zeros_like(done), torch.zeros(num_envs, device=env.device)
    length = torch.zeros(num_envs, device=env.device)
    for _ in range(env.max_cycles):
        action = act(torch.stack([obs[a] for a in agents], dim=1))
        obs, _, term, trunc, infos = env.step({a: action[:, i] for i, a in enumerate(agents)})
        info = infos[agents[0]]
        first = (term[agents[0]] | trunc[agents[0]]) & ~done
        success |= first & info["episode"]["success"]
        ret = torch.where(first, info["episode"]["return"].to(ret.dtype), ret)
        length = torch.where(first, info["episode"]["length"].to(ret.dtype), length)
        done |= first
        if bool(done.all()):
            break
    return {
        "success_rate": success.float().mean().item(),
        "return": ret.mean().item(),
        "length": length.mean().item(),
    }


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


def build(args: argparse.Namespace) -> tuple[Any, Any, Any]:
    """The multi-agent TorchRL env, the shared stochastic actor and the centralized critic."""
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal

    from diffaero_envs.wrappers.torchrl import make_torchrl_marl_env

    env = make_torchrl_marl_env(
        ENV_ID,
        args.num_envs,
        n_agents=args.n_agents,
        device=args.device,
        seed=args.seed,
        dynamics=args.dynamics,
    )
    obs_dim = env.observation_spec["agents", "observation"].shape[-1]
    act_dim = env.full_action_spec["agents", "action"].shape[-1]
    state_dim = env.observation_spec["state"].shape[-1]
    net = nn.Sequential(
        MultiAgentMLP(
            obs_dim,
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
    critic = TensorDictModule(
        StateCritic(state_dim, args.n_agents, args.hidden).to(args.device),
        in_keys=["state"],
        out_keys=[("agents", "state_value")],
    )
    return env, actor, critic


def train(args: argparse.Namespace) -> dict[str, Any]:
    """Train, evaluate before/after (and every ``eval_every`` batches); return the results."""
    from tensordict import TensorDict
    from torch.utils.tensorboard import SummaryWriter
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from torchrl.objectives import ClipPPOLoss, ValueEstimators
    from tqdm import tqdm

    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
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
    optim = torch.optim.Adam(loss_fn.parameters(), lr=args.lr)
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(frames, device=args.device),
        sampler=SamplerWithoutReplacement(),
        batch_size=frames // args.minibatches,
    )
    writer = SummaryWriter(args.logdir)
    env_kw = {"dynamics": args.dynamics, "device": args.device}

    def run_eval() -> dict[str, float]:
        def act(obs: torch.Tensor) -> torch.Tensor:
            td = TensorDict(
                {"agents": TensorDict({"observation": obs}, obs.shape[:2])}, obs.shape[:1]
            )
            return actor(td)["agents", "action"]

        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return evaluate(act, args.eval_envs, args.n_agents, seed=10_000 + args.seed, **env_kw)

    before = run_eval()
    curve: list[dict[str, float]] = []
    steps, train_s, start = 0, 0.0, time.perf_counter()
    bar = tqdm(total=args.total_steps, disable=args.no_progress, unit="step", mininterval=2.0)
    for batch_idx, data in enumerate(collector):
        steps += data.numel()
        shape = data.get_item_shape(("next", "agents", "reward"))
        for key in ("done", "terminated"):  # the agent-level flags GAE expects
            data.set(("next", "agents", key), data.get(("next", key)).unsqueeze(-1).expand(shape))
        for _ in range(args.epochs):
            with torch.no_grad():
                loss_fn.value_estimator(data)
            buffer.extend(data.reshape(-1))
            for _ in range(args.minibatches):
                losses = loss_fn(buffer.sample())
                loss = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
                optim.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(loss_fn.parameters(), 1.0)
                optim.step()
        bar.update(data.numel())
        writer.add_scalar("train/reward", data["next", "agents", "reward"].mean().item(), steps)
        train_s += time.perf_counter() - start
        if args.eval_every and (batch_idx + 1) % args.eval_every == 0:
            curve.append({"env_steps": steps, "wall_s": train_s, **run_eval()})
            writer.add_scalar("eval/success_rate", curve[-1]["success_rate"], steps)
            bar.set_postfix(success=f"{curve[-1]['success_rate']:.2f}")
        start = time.perf_counter()
        if args.time_budget is not None and train_s >= args.time_budget:
            break
    bar.close()
    collector.shutdown()
    if curve and curve[-1]["env_steps"] == steps:  # just evaluated
        after = {k: curve[-1][k] for k in before}
    else:
        after = run_eval()
        curve.append({"env_steps": steps, "wall_s": train_s, **after})
    writer.close()
    checkpoint = Path(args.logdir) / "checkpoint.pt"
    torch.save(
        {"actor": actor.state_dict(), "critic": critic.state_dict(), "args": vars(args)},
        checkpoint,
    )
    return {
        "library": "torchrl_mappo",
        "before": before,
        "after": after,
        "env_steps": steps,
        "train_s": train_s,
        "curve": curve,
        "checkpoint": str(checkpoint),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Parse options, train, print the evaluation."""
    args = parse_args(argv)
    result = train(args)
    b, a = result["before"], result["after"]
    print(f"trained {result['env_steps']} world steps in {result['train_s']:.1f} s")
    print(f"success rate: untrained {b['success_rate']:.3f} -> trained {a['success_rate']:.3f}")
    print(f"team return:  untrained {b['return']:.1f} -> trained {a['return']:.1f}")
    print(f"checkpoint: {result['checkpoint']}")
    return result


if __name__ == "__main__":
    main()
