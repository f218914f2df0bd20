"""Why a trained ObstacleAvoidance policy fails: the collisions, and were their obstacles seen.

Runs the deterministic policy of a saved learner checkpoint (``--save-dir`` of learning.py)
for one episode in each of ``--episodes`` fresh envs and reports every episode's outcome
(success, ground or obstacle collision, out of bounds, time-out near or far from the target),
overall and per height of the target above the ground; the collisions by kind (ground,
spheres, boxes, cylinders); and, for every obstacle collision, whether the obstacle it hit was
visible to the camera before the hit: the obstacle is rendered alone (the other obstacles and
the ground removed) at the poses of the last steps. Also the speed and the angle between the
camera axis and the velocity at the hit. Camera sensor only.

    python benchmarks/oa_failures.py CHECKPOINT --algo sha2c --episodes 1024 \
        --env-set privileged_layout=sorted
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math

import gymnasium as gym
import torch

import diffaero_envs  # noqa: F401
from diffaero_envs.learners import ALGORITHMS
from diffaero_envs.math.rotations import quat_to_rotmat
from diffaero_envs.scene.obstacles import Scene, nearest_offsets

WINDOWS = (1, 5, 15, 30, 60, 90)  # steps before the hit (30 steps = 1 s)
TIMEOUT_NEAR_M = 3.0  # a time-out this close to the target counts as "near"
OUTCOMES = ("success", "ground", "obstacle", "out_of_bounds", "timeout_near", "timeout_far")


def rollout(env: gym.vector.VectorEnv, policy: torch.nn.Module, seed: int) -> dict:
    """One episode per env: poses per step, the first scene, end step and outcome per env."""
    core = env.unwrapped.core
    n, steps = core.num_envs, core.max_steps + 1
    pos, quat, vel = (torch.zeros(steps, n, k) for k in (3, 4, 3))
    end = torch.full((n,), -1)
    done, term, succ = (torch.zeros(n, dtype=torch.bool) for _ in range(3))
    obs, _ = env.reset(seed=seed)
    ts = core.task_state
    scene = Scene(**{f.name: getattr(ts.scene, f.name).clone() for f in dataclasses.fields(Scene)})
    mount = ts.mount.clone()
    target = ts.target[:, 0].clone()
    for t in range(steps):
        pos[t], quat[t], vel[t] = (
            core.state.position[:, 0],
            core.state.quat[:, 0],
            core.state.velocity[:, 0],
        )
        obs, _, te, tr, info = env.step(policy(obs))
        new = (te | tr) & ~done
        end[new], term[new] = t, te[new]
        succ[new] = info["episode_stats"]["success"][new].bool()
        done |= te | tr
        if bool(done.all()):
            break
    return {"pos": pos, "quat": quat, "vel": vel, "end": end, "term": term, "succ": succ,
            "scene": scene, "mount": mount, "target": target}  # fmt: skip


def only_obstacle(scene: Scene, index: torch.Tensor) -> Scene:
    """Each row's scene with only obstacle ``index`` (storage order) and no ground."""
    keep = torch.nn.functional.one_hot(index, scene.cull_radius.shape[1]).bool()
    alone = scene.with_enabled(keep & (scene.cull_radius > -math.inf))
    return dataclasses.replace(alone, ground_z=torch.full_like(scene.ground_z, -math.inf))


def _mean(x: torch.Tensor) -> float | None:
    """The mean of ``x`` as a float, ``None`` if it is empty."""
    return x.float().mean().item() if x.numel() else None


def outcomes(core: object, run: dict, ground: torch.Tensor) -> list[str]:
    """Each episode's end: success, ground or obstacle hit, out of bounds, time-out near/far."""
    last = run["end"].clamp_min(0)
    rows = torch.arange(len(last))
    near = (run["pos"][last, rows] - run["target"]).norm(dim=-1) < TIMEOUT_NEAR_M
    timeout = run["end"] + 1 >= core.max_steps
    kinds = []
    for i in range(len(last)):
        if run["succ"][i]:
            kinds.append("success")
        elif run["term"][i]:
            kinds.append("ground" if bool(ground[i]) else "obstacle")
        elif timeout[i]:
            kinds.append("timeout_near" if bool(near[i]) else "timeout_far")
        else:
            kinds.append("out_of_bounds")
    return kinds


def by_target_height(run: dict, kinds: list[str]) -> list[dict]:
    """Outcome shares per layer of the target lattice (SPEC.md 7.3: 10 heights)."""
    height = run["target"][:, 2] - run["scene"].ground_z
    layers = torch.unique(torch.round(height, decimals=3))
    table = []
    for h in layers.tolist():
        rows = [i for i in range(len(kinds)) if abs(float(height[i]) - h) < 1e-2]
        shares = {k: sum(kinds[i] == k for i in rows) / len(rows) for k in OUTCOMES}
        table.append({"target_height_m": round(h, 2), "episodes": len(rows), **shares})
    return table


def analyse(core: object, run: dict) -> dict:
    """Collision split and visibility of the obstacle hit, per obstacle collision."""
    rows = run["term"].nonzero().squeeze(1)
    last = run["end"][rows]
    p_last = run["pos"][last, rows]
    sub = run["scene"].select(rows)
    _, dist = nearest_offsets(sub, p_last.unsqueeze(1), include_ceiling=core.task.room)
    d_min, hit = dist[:, 0, : sub.cull_radius.shape[1]].min(dim=1)
    ground = (p_last[:, 2] - sub.ground_z) < d_min
    s, b, _ = sub.counts
    alone = only_obstacle(sub, hit)
    seen = torch.zeros(len(rows), max(WINDOWS), dtype=torch.bool)
    gap = torch.full((len(rows), max(WINDOWS)), math.nan)
    for k in range(max(WINDOWS)):
        t = (last - k).clamp_min(0)
        p, q = run["pos"][t, rows].unsqueeze(1), run["quat"][t, rows].unsqueeze(1)
        image = core.task.render(alone, p, q, run["mount"][rows], None)
        seen[:, k] = (image.flatten(1) > 0).any(1) & (last >= k)
        gap[:, k] = nearest_offsets(alone, p, include_ceiling=False)[1][:, 0].min(1).values
    obstacle = ~ground
    first = torch.where(seen, torch.arange(max(WINDOWS)), -1).max(1).values
    visible = obstacle & (first >= 0)
    axis = (quat_to_rotmat(run["quat"][last, rows]) @ run["mount"][rows, 0])[..., :, 0]
    v = run["vel"][last, rows]
    angle = torch.rad2deg(
        torch.acos(((axis * v).sum(-1) / v.norm(dim=-1).clamp_min(1e-9)).clamp(-1, 1))
    )
    n = run["succ"].shape[0]
    ground_rows = torch.zeros(n, dtype=torch.bool)
    ground_rows[rows] = ground
    kinds = outcomes(core, run, ground_rows)
    return {
        "episodes": n,
        "success": run["succ"].float().mean().item(),
        "collisions": {
            "ground": int(ground.sum()),
            "spheres": int((obstacle & (hit < s)).sum()),
            "boxes": int((obstacle & (hit >= s) & (hit < s + b)).sum()),
            "cylinders": int((obstacle & (hit >= s + b)).sum()),
        },  # fmt: skip
        "other_failures": int((~run["succ"] & ~run["term"]).sum()),
        "outcomes": {k: sum(x == k for x in kinds) / n for k in OUTCOMES},
        "by_target_height": by_target_height(run, kinds),
        "hit_obstacle_visible_within_last_steps": {
            str(w): _mean(seen[obstacle, :w].any(1)) for w in WINDOWS
        },
        "first_seen_within_3s_before_hit_s": _mean(first[visible] * core.dt),
        "first_seen_within_3s_surface_distance_m": _mean(gap[visible, first[visible]]),
        "speed_at_hit_m_s": _mean(v.norm(dim=-1)[obstacle]),
        "camera_axis_to_velocity_deg_q10_q50_q90": (
            torch.quantile(angle[obstacle], torch.tensor([0.1, 0.5, 0.9])).tolist()
            if bool(obstacle.any())
            else None
        ),
    }


def main() -> None:
    """Parse the arguments, roll out, print the report as JSON."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("checkpoint")
    parser.add_argument("--algo", default="sha2c", choices=sorted(ALGORITHMS))
    parser.add_argument("--episodes", type=int, default=1024)
    parser.add_argument("--dynamics", default="pmc")
    parser.add_argument("--seed", type=int, default=10_000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--env-set", nargs="*", default=[], help="env keywords KEY=VALUE (JSON values)"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    kwargs = {}
    for item in args.env_set:
        key, value = item.split("=", 1)
        try:
            kwargs[key] = json.loads(value)
        except json.JSONDecodeError:
            kwargs[key] = value
    env = gym.make_vec("DiffAero/ObstacleAvoidance-v0", num_envs=args.episodes, seed=args.seed,
                       dynamics=args.dynamics, sensor="camera", **kwargs)  # fmt: skip
    policy = ALGORITHMS[args.algo].load(args.checkpoint, env).policy
    with torch.no_grad():
        report = analyse(env.unwrapped.core, rollout(env, policy, args.seed))
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
