"""Short trainings: the learners learn, resume exactly, keep memory flat and stay finite.

Each training runs single-threaded (``torch.set_num_threads(1)``): on a shared 2-core machine
small batched workloads run many times faster that way than with two contending threads.
"""

from __future__ import annotations

import importlib.util
import math
import time
from pathlib import Path

import gymnasium as gym
import pytest
import torch

import diffaero_envs  # noqa: F401  (registers the ids)
from diffaero_envs.learners import BPTT, SHA2C, SHAC, Learner
from diffaero_envs.learners.logger import has_tensorboard
from diffaero_envs.testing.point_reach import PointReachEnv

ENV_ID = "DiffAero/PositionControl-v0"


pytestmark = pytest.mark.usefixtures("one_thread")


def _pc(num_envs: int, seed: int = 0, **kw):
    return gym.make_vec(ENV_ID, num_envs=num_envs, seed=seed, **kw)


def _flat_params(learner: Learner) -> torch.Tensor:
    tensors = [t for m in learner.modules().values() for t in m.state_dict().values()]
    return torch.cat([t.detach().float().reshape(-1) for t in tensors])


# ----------------------------------------------------------------------------------------------
# learning
# ----------------------------------------------------------------------------------------------
def test_bptt_reaches_the_known_optimum_on_the_toy_env() -> None:
    env = PointReachEnv(num_envs=64, max_steps=4, seed=0)
    learner = BPTT(env, rollout_steps=8, hidden_sizes=(64, 64), progress=False, log_interval=50)
    first = None

    def record(lr: Learner, log: dict | None) -> None:
        nonlocal first
        if log is not None and first is None:
            first = log["actor_loss"]

    learner.learn(64 * 8 * 300, callback=record)
    assert learner.iteration == 300
    # the optimum: a = −x / gain = −2x reaches 0 in one step, so every later loss is ~0
    x = torch.linspace(-0.4, 0.4, 41).unsqueeze(-1)
    with torch.no_grad():
        action = learner.policy(x)
    assert torch.allclose(action, -2.0 * x, atol=0.1), (action + 2 * x).abs().max()
    final = learner.history[-1]["actor_loss"]  # the optimal loss is 0
    assert final < 2e-4 and final < first / 20
    stats = learner.evaluate(PointReachEnv(num_envs=32, seed=5), episodes=32)
    assert stats["success_rate"] == 1.0 and stats["episodes"] == 32


@pytest.mark.parametrize("cls", [SHAC, SHA2C], ids=["shac", "sha2c"])
def test_critic_learners_improve_success_on_position_control(cls) -> None:
    env = _pc(128, seed=0)
    eval_env = _pc(64, seed=1)
    learner = cls(env, progress=False, log_interval=10)
    before = learner.evaluate(eval_env, episodes=64, seed=7)
    start = time.process_time()
    best = 0.0
    while time.process_time() - start < 50.0 and best < 0.9 and learner.iteration < 150:
        learner.learn(128 * 32 * 10)
        best = max(best, learner.evaluate(eval_env, episodes=64, seed=7)["success_rate"])
    assert before["success_rate"] < 0.2, before
    assert best >= 0.7 and best >= before["success_rate"] + 0.5, (before, best)
    assert math.isfinite(learner.history[-1]["critic_loss"])


def test_multi_agent_and_dict_observations_learn_on_the_toy_env() -> None:
    for cls, kw, env_kw in [
        (SHAC, {"centralized_critic": True}, {"n_agents": 3}),
        (SHAC, {}, {"n_agents": 3}),
        (SHA2C, {}, {"n_agents": 3}),
        (SHAC, {"encoder": "cnn"}, {"perception": True}),
        (BPTT, {"encoder": "rnn", "rnn_hidden": 32}, {}),
    ]:
        env = PointReachEnv(num_envs=32, max_steps=8, seed=0, **env_kw)
        eval_env = PointReachEnv(num_envs=32, max_steps=8, seed=3, **env_kw)
        learner = cls(env, rollout_steps=8, hidden_sizes=(32, 32), progress=False, **kw)
        # the optimal return is 8 per agent (x' = 0 at every step): compare the gaps to it
        best = 8.0 * env.n_agents
        before = best - learner.evaluate(eval_env, 32)["return"]
        learner.learn(32 * 8 * 60)
        after = best - learner.evaluate(eval_env, 32)["return"]
        assert after < 0.25 * before, (cls.__name__, kw, env_kw, before, after)


@pytest.mark.parametrize(
    ("env_id", "cls", "kw"),
    [
        ("DiffAero/ObstacleAvoidance-v0", SHA2C, {"encoder": "cnn"}),
        ("DiffAero/ObstacleAvoidance-v0", SHAC, {"encoder": "rcnn", "rnn_hidden": 32}),
        ("DiffAero/MultiAgentPositionControl-v0", SHAC, {"centralized_critic": True}),
        ("DiffAero/MultiAgentPositionControl-v0", SHA2C, {}),
    ],
    ids=["oa-sha2c-cnn", "oa-shac-rcnn", "mapc-shac-central", "mapc-sha2c"],
)
def test_learners_on_perception_and_multi_agent_envs(env_id, cls, kw, tmp_path: Path) -> None:
    if env_id not in gym.registry:
        pytest.skip(f"{env_id} is not registered yet")
    env = gym.make_vec(env_id, num_envs=8, seed=0)
    learner = cls(env, rollout_steps=8, hidden_sizes=(32, 32), progress=False, **kw)
    learner.learn(8 * 8 * 3)
    log = learner.history[-1]
    assert math.isfinite(log["actor_loss"]) and math.isfinite(log["critic_loss"])
    assert torch.isfinite(_flat_params(learner)).all()
    obs, _ = env.reset(seed=1)
    with torch.no_grad():
        action = learner.policy(obs)
    assert action.shape == env.action_space.shape and float(action.abs().max()) <= 1.0
    resumed = Learner.load(learner.save(tmp_path / "ckpt.pt"), env)
    assert torch.equal(_flat_params(resumed), _flat_params(learner))


# ----------------------------------------------------------------------------------------------
# checkpoints, memory, finiteness
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("cls", [SHAC, SHA2C, BPTT], ids=["shac", "sha2c", "bptt"])
def test_checkpoint_resume_reproduces_the_next_update(cls, tmp_path: Path) -> None:
    kw = {"rollout_steps": 8, "hidden_sizes": (32, 32), "normalize_obs": True, "progress": False}
    if cls is BPTT:
        kw["stochastic"] = True
    learner = cls(_pc(16), **kw)
    learner.learn(16 * 8 * 3)
    path = learner.save(tmp_path / "ckpt.pt")
    learner.reset()  # the env is not part of the checkpoint: both runs start from a reset
    learner.learn(16 * 8)
    resumed = Learner.load(path, _pc(16))
    assert type(resumed) is cls and resumed.iteration == 3
    assert resumed.env_steps == 16 * 8 * 3
    assert resumed.obs_normalizer.count.item() == 16 * 8 * 3
    resumed.learn(16 * 8)
    assert torch.equal(_flat_params(learner), _flat_params(resumed))
    # the optimizer state continued too (Adam's step counter)
    step = resumed.actor_optim.state_dict()["state"][0]["step"]
    assert int(step) == 4
    with pytest.raises(ValueError, match="not SHA2C|not SHAC|not BPTT"):
        other = SHA2C if cls is not SHA2C else SHAC
        other.load(path, _pc(16))


def test_checkpoint_rejects_another_observation_space(tmp_path: Path) -> None:
    learner = SHAC(PointReachEnv(num_envs=4), rollout_steps=2, progress=False)
    path = learner.save(tmp_path / "toy.pt")
    with pytest.raises(ValueError, match="observation space"):
        SHAC.load(path, _pc(4))


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


def test_memory_does_not_grow_across_rollouts() -> None:
    learner = SHAC(_pc(64), rollout_steps=16, progress=False, log_interval=5)
    learner.learn(64 * 16 * 10)
    base = _rss_mb()
    learner.learn(64 * 16 * 30)
    # one leaked rollout graph of 64 envs x 16 steps holds several MB; 30 would be > 100 MB
    assert _rss_mb() - base < 30.0
    assert learner._obs.grad_fn is None  # the graph is cut between rollouts


def test_no_nan_in_a_thousand_update_run_with_randomization() -> None:
    env = _pc(8, dynamics="quad", randomize=True)
    learner = SHAC(
        env,
        rollout_steps=4,
        hidden_sizes=(32, 32),
        critic_minibatches=2,
        progress=False,
        log_interval=50,
    )
    learner.learn(8 * 4 * 1000)
    assert learner.iteration == 1000
    assert torch.isfinite(_flat_params(learner)).all()
    for log in learner.history:
        bad = {k: v for k, v in log.items() if not math.isfinite(v)}
        assert not bad, bad


# ----------------------------------------------------------------------------------------------
# logging
# ----------------------------------------------------------------------------------------------
def test_logs_hold_losses_reward_terms_episodes_and_fps(tmp_path: Path, capsys) -> None:
    learner = SHA2C(_pc(32), rollout_steps=16, log_interval=2, log_dir=str(tmp_path / "tb"))
    learner.learn(32 * 16 * 4)
    log = learner.history[-1]
    for key in ("actor_loss", "critic_loss", "actor_grad_norm", "critic_grad_norm", "fps"):
        assert key in log and math.isfinite(log[key]), key
    assert {"reward_terms/vel", "loss_terms/vel", "reward_terms/pos"} <= set(log)
    assert log["fps"] > 0 and log["env_steps"] == 32 * 16 * 4
    if has_tensorboard():
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

        acc = EventAccumulator(str(tmp_path / "tb"))
        acc.Reload()
        tags = set(acc.Tags()["scalars"])
        assert {"actor_loss", "fps", "reward_terms/vel", "critic_grad_norm"} <= tags


def test_callback_can_stop_training() -> None:
    learner = BPTT(PointReachEnv(num_envs=4), rollout_steps=2, progress=False)
    learner.learn(10_000, callback=lambda lr, log: lr.iteration < 3)
    assert learner.iteration == 3


# ----------------------------------------------------------------------------------------------
# examples
# ----------------------------------------------------------------------------------------------
def _example(name: str):
    path = Path(__file__).resolve().parents[2] / "examples" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_training_examples_train_save_and_resume(tmp_path: Path, capsys) -> None:
    common = ["--num-envs", "16", "--steps", "512", "--rollout-steps", "8", "--no-progress"]
    common += ["--eval-episodes", "16", "--threads", "1"]
    ckpt = tmp_path / "shac.pt"
    _example("train_shac").main([*common, "--save", str(ckpt)])
    assert ckpt.is_file()
    _example("train_shac").main([*common, "--resume", str(ckpt)])
    _example("train_sha2c").main(common)
    _example("train_bptt").main([*common, "--stochastic", "--dynamics", "quad"])
    out = capsys.readouterr().out
    assert out.count("success rate") == 4 and "checkpoint:" in out


def test_quickstart_writes_curve_gif_and_checkpoint(tmp_path: Path) -> None:
    final = _example("quickstart").main(
        ["--seconds", "1", "--num-envs", "16", "--gif-steps", "30", "--out", str(tmp_path)]
    )
    assert 0.0 <= final["success_rate"] <= 1.0 and final["env_steps"] > 0
    assert (tmp_path / "learning_curve.png").stat().st_size > 1000
    gif = (tmp_path / "policy.gif").read_bytes()
    assert gif[:6] in (b"GIF87a", b"GIF89a") and len(gif) > 1000
    assert SHAC.load(tmp_path / "shac.pt", _pc(4)).iteration > 0


def test_learning_benchmark_smoke(tmp_path: Path) -> None:
    """One tiny run end to end: JSON with the machine named and the curve, and a PNG."""
    import json
    import subprocess
    import sys

    script = Path(__file__).resolve().parents[2] / "benchmarks" / "learning.py"
    stem = tmp_path / "learning"
    cmd = [sys.executable, str(script), "--algos", "bptt", "--num-envs", "8", "--budget-s", "0.1"]
    cmd += ["--eval-every", "1", "--eval-episodes", "8", "--out", str(stem)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    payload = json.loads(stem.with_suffix(".json").read_text())
    assert payload["machine"] and payload["git_sha"] and payload["torch"]
    (run,) = payload["runs"]
    steps = [p["env_steps"] for p in run["curve"]]
    assert run["algorithm"] == "bptt" and len(steps) >= 2  # the untrained point, then chunks
    assert steps == [8 * 32 * i for i in range(len(steps))]
    assert all(0.0 <= p["success_rate"] <= 1.0 for p in run["curve"])
    assert stem.with_suffix(".png").stat().st_size > 1000


def test_learning_benchmark_step_budget_and_run_metadata(tmp_path: Path) -> None:
    """``--budget-steps`` stops at the env-step budget; each run records load and config."""
    import json
    import subprocess
    import sys

    script = Path(__file__).resolve().parents[2] / "benchmarks" / "learning.py"
    stem = tmp_path / "learning"
    cmd = [sys.executable, str(script), "--algos", "bptt", "--num-envs", "8", "--budget-s", "600"]
    cmd += ["--budget-steps", "512", "--no-early-stop", "--eval-every", "1", "--eval-episodes", "8"]
    cmd += ["--rollout-steps", "32", "--save-dir", str(tmp_path), "--out", str(stem)]
    cmd += ["--set", "normalize_obs=true", "hidden_sizes=[16,8]", "lr_schedule=linear"]
    cmd += ["lr_schedule_steps=512", "lr_final_ratio=0.1"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    (run,) = json.loads(stem.with_suffix(".json").read_text())["runs"]
    assert [p["env_steps"] for p in run["curve"]] == [0, 256, 512]
    assert run["learner_config"]["rollout_steps"] == 32 and run["loadavg_1min"]["max"] >= 0
    config = run["learner_config"]  # --set overrides, values read as JSON
    assert config["normalize_obs"] is True and config["hidden_sizes"] == [16, 8]
    assert config["lr_schedule"] == "linear" and config["lr_schedule_steps"] == 512
    from diffaero_envs.learners.checkpoint import load_checkpoint

    saved = load_checkpoint(tmp_path / "bptt_pmc.pt")  # rewritten after every evaluation
    assert saved["counters"]["env_steps"] == 512
