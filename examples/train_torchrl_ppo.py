"""Train PositionControl with TorchRL's PPO through ``diffaero_envs.wrappers.torchrl``.

The batched torch env is a native TorchRL ``EnvBase`` (TorchRL resets finished envs itself, so the
terminal observation is in ``("next", "observation")`` and GAE bootstraps at truncations). The
standard TorchRL recipe: ``ObservationNorm`` (statistics from a random rollout), a ``TanhNormal``
actor, a critic on the observation and the privileged state, ``Collector``, ``GAE`` and
``ClipPPOLoss``. TensorBoard logs and the checkpoint go to ``--logdir``; the success rate of the
untrained and the trained (deterministic) policy on fresh episodes is printed at the end. The
env uses the ``"rl"`` reward preset (SPEC.md 7.2). Needs
``pip install "diffaero-envs[torchrl]" tensorboard tqdm``.

    python examples/train_torchrl_ppo.py --total-steps 10000000
    tensorboard --logdir runs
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
    SINGLE_AGENT_ID,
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
    p = base_parser(__doc__, logdir="runs/torchrl_ppo", lr=1e-3, eval_every="batches")
    p.add_argument("--total-steps", type=int, default=10_000_000, help="env steps to train")
    p.add_argument("--num-envs", type=int, default=512)
    p.add_argument("--steps-per-env", type=int, default=32, help="rollout length per batch")
    p.add_argument("--hidden", type=int, default=128)
    p.add_argument("--epochs", type=int, default=5)
    p.add_argument("--minibatches", type=int, default=4)
    p.add_argument("--lmbda", type=float, default=0.95)
    p.add_argument("--entropy-coef", type=float, default=0.0)
    p.add_argument("--reward-scale", type=float, default=0.1, help="training reward factor")
    return p.parse_args(argv)


def mlp(n_in: int, n_out: int, hidden: int) -> nn.Sequential:
    """Two hidden ELU layers."""
    return nn.Sequential(
        nn.Linear(n_in, hidden),
        nn.ELU(),
        nn.Linear(hidden, hidden),
        nn.ELU(),
        nn.Linear(hidden, n_out),
    )


class Critic(nn.Module):
    """Value of the concatenated (normalized) observation and privileged state."""

    def __init__(self, n_in: int, hidden: int) -> None:
        super().__init__()
        self.net = mlp(n_in, 1, hidden)

    def forward(self, obs: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """``V(obs, state)`` ``[..., 1]``."""
        return self.net(torch.cat([obs, state], dim=-1))


def build(args: argparse.Namespace) -> tuple[Any, Any, Any]:
    """The normalized TorchRL env, the stochastic actor and the critic."""
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torchrl.envs import Compose, ObservationNorm, RewardScaling, TransformedEnv
    from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator

    from diffaero_envs.wrappers.torchrl import make_torchrl_env

    kw = env_kwargs(args)
    device = kw.pop("device")
    base = make_torchrl_env(SINGLE_AGENT_ID, args.num_envs, device, seed=args.seed, **kw)
    keys = ["observation", "privileged_state"]
    norms = [ObservationNorm(in_keys=[k], standard_normal=True) for k in keys]
    # rewards scaled so that value targets stay O(1-10): the critic's l2 loss then does not
    # dominate the gradient norm clipped jointly with the actor's
    scale = RewardScaling(loc=0.0, scale=args.reward_scale)
    env = TransformedEnv(base, Compose(*norms, scale))
    for norm in norms:  # statistics of a short random rollout, then fixed
        norm.init_stats(num_iter=64, reduce_dim=(0, 1), cat_dim=1)
    obs_dim = base.observation_spec["observation"].shape[-1]
    state_dim = base.observation_spec["privileged_state"].shape[-1]
    act_dim = base.action_spec.shape[-1]
    net = nn.Sequential(mlp(obs_dim, 2 * act_dim, args.hidden), NormalParamExtractor())
    actor = ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        spec=base.action_spec,
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0},
        return_log_prob=True,
    ).to(args.device)
    critic = ValueOperator(Critic(obs_dim + state_dim, args.hidden), in_keys=keys).to(args.device)
    return env, actor, critic


def train(args: argparse.Namespace) -> dict[str, Any]:
    """Train, evaluate before/after (and every ``eval_every`` batches); return the results."""
    setup(args)
    from tensordict import TensorDict
    from torch.utils.tensorboard import SummaryWriter
    from torchrl.collectors import Collector
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE
    from tqdm import tqdm

    env, actor, critic = build(args)
    obs_norm = env.transform[0]
    frames = args.num_envs * args.steps_per_env
    total = -(-args.total_steps // frames) * frames  # whole batches
    collector = Collector(
        env,
        actor,  # the collector steps this very module: no weight sync needed
        frames_per_batch=frames,
        total_frames=total,
        device=args.device,
        auto_register_policy_transforms=False,
    )
    advantage = GAE(gamma=args.gamma, lmbda=args.lmbda, value_network=critic, average_gae=True)
    loss_fn = ClipPPOLoss(
        actor, critic, clip_epsilon=0.2, entropy_coeff=args.entropy_coef, loss_critic_type="l2"
    )
    optim, buffer = torchrl_ppo_parts(loss_fn, frames, args)
    writer = SummaryWriter(args.logdir)
    env_kw = env_kwargs(args)

    def run_eval() -> dict[str, float]:
        def act(obs: torch.Tensor) -> torch.Tensor:
            td = obs_norm(TensorDict({"observation": obs}, batch_size=[obs.shape[0]]))
            return actor(td)["action"]

        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return evaluate(act, args.eval_envs, 10_000 + args.seed, **env_kw)

    clock = TrainClock(args, run_eval)
    steps = 0
    bar = tqdm(total=args.total_steps, disable=args.no_progress, unit="step", mininterval=2.0)
    clock.start()
    for batch_idx, data in enumerate(collector):
        steps += data.numel()
        losses = torchrl_ppo_update(data, advantage, loss_fn, optim, buffer, args)
        bar.update(data.numel())
        done = data["next", "done"]
        if done.any():
            writer.add_scalar("train/episode_reward_step", data["next", "reward"].mean(), steps)
            writer.add_scalar("train/success", data["next", "success"][done].float().mean(), steps)
        writer.add_scalar("loss/objective", losses["loss_objective"].item(), steps)
        if args.eval_every and (batch_idx + 1) % args.eval_every == 0:
            point = clock.evaluate(steps)
            writer.add_scalar("eval/success_rate", point["success_rate"], steps)
            bar.set_postfix(success=f"{point['success_rate']:.2f}")
        if clock.should_stop():
            break
    bar.close()
    collector.shutdown()
    checkpoint = Path(args.logdir) / "checkpoint.pt"
    result = clock.finish("torchrl", steps, str(checkpoint))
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
    report(result)
    return result


if __name__ == "__main__":
    raise SystemExit(exit_code(main()))
