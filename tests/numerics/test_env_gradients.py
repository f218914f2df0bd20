"""Gradients through the env (SPEC.md 3.1 gradient decay, 12 item 8; DESIGN.md section 4).

All in float64 with randomization off. The finite-difference reference re-runs a second env
with the same seed, so both see the same episodes.

The finite-difference quantity is the velocity part (and ``a_total`` / body rates) of
``info["final_state"]``: positions and attitude are detached there by design, and the loss
contains stop-gradients (target velocity, point-mass jerk reference) that finite differences
would see. Point masses run with ``point_mass={"action_frame": "world"}``: in the local frame
the command is rotated by the yaw of the gradient-free point-mass attitude (SPEC.md 3.4), which
autograd treats as a constant.
"""

from __future__ import annotations

import math

import pytest
import torch
from conftest import DYNAMICS, POINT_MASS, hover_physical, make_vec, normalized

N = 4
K = 10  # steps
SEED = 21
DT = 1.0 / 30.0
GRAD_SLICE = slice(7, 13)  # final_state: v (world) and a_total (point mass) or ω (quads)


def make(dynamics: str, alpha: float = 0.0):
    kwargs = {"point_mass": {"action_frame": "world"}} if dynamics in POINT_MASS else {}
    return make_vec(
        dynamics, num_envs=N, seed=SEED, dtype="float64", alpha=alpha, randomize=False, **kwargs
    )


def actions(env) -> list[torch.Tensor]:
    """K normalized actions near hover, well inside (-1, 1) so no clamp is active."""
    env.reset(seed=SEED)
    hover = normalized(env, hover_physical(env))
    gen = torch.Generator().manual_seed(5)
    out = []
    for _ in range(K):
        noise = 0.2 * torch.rand(hover.shape, generator=gen, dtype=torch.float64) - 0.1
        out.append((hover + noise).clamp(-0.9, 0.9))
    return out


def rollout(env, seq: list[torch.Tensor], steps: int = K):
    """Reset with SEED and step ``seq``; returns the infos."""
    env.reset(seed=SEED)
    infos = []
    for t in range(steps):
        _, _, terminated, truncated, info = env.step(seq[t])
        assert not (terminated | truncated).any()  # no reset inside the window
        infos.append(info)
    return infos


def quantity(infos, weights: torch.Tensor) -> torch.Tensor:
    """Per-env smooth quantity ``Σ_t w · final_state_t[v, a_total | ω]``, ``[N]``."""
    return sum((info["final_state"][:, GRAD_SLICE] * weights).sum(-1) for info in infos)


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_diff_reward_gradient_is_finite_and_nonzero(dynamics):
    env = make(dynamics)
    seq = actions(env)
    first = seq[0].clone().requires_grad_(True)
    infos = rollout(env, [first, *seq[1:]], steps=5)
    total = sum(info["diff_reward"] for info in infos)
    (grad,) = torch.autograd.grad(total.sum(), first)
    assert torch.isfinite(grad).all()
    assert (grad.abs().sum(-1) > 0).all()  # every env's reward depends on its first action


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_gradient_matches_central_differences(dynamics):
    env, twin = make(dynamics), make(dynamics)
    seq = actions(env)
    weights = torch.linspace(0.5, 1.5, 6, dtype=torch.float64)
    first = seq[0].clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(quantity(rollout(env, [first, *seq[1:]]), weights).sum(), first)

    eps = 1e-6
    fd = torch.zeros_like(grad)
    with torch.no_grad():
        for j in range(grad.shape[1]):
            step = torch.zeros_like(first)
            step[:, j] = eps  # envs are independent: perturb component j of every env at once
            plus = quantity(rollout(twin, [seq[0] + step, *seq[1:]]), weights)
            minus = quantity(rollout(twin, [seq[0] - step, *seq[1:]]), weights)
            fd[:, j] = (plus - minus) / (2 * eps)
    assert grad.abs().max() > 1e-3
    scale = grad.abs().max()
    torch.testing.assert_close(grad, fd, rtol=1e-6, atol=1e-6 * scale)


def _state_grads(dynamics: str, alpha: float, k: int, part: slice) -> torch.Tensor:
    env = make(dynamics, alpha=alpha)
    seq = actions(env)
    first = seq[0].clone().requires_grad_(True)
    infos = rollout(env, [first, *seq[1:]], steps=k)
    (grad,) = torch.autograd.grad(infos[-1]["final_state"][:, part].sum(), first)
    return grad


@pytest.mark.parametrize("k", [1, 4])
@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_gradient_decay_scales_by_exp_minus_alpha_k_dt(dynamics, k):
    alpha = 1.5
    # v, and the body rates of quad (simple_quad without rate lag sets ω = ω_des every step)
    parts = [slice(7, 10)] + ([slice(10, 13)] if dynamics == "quad" else [])
    for part in parts:
        g0 = _state_grads(dynamics, 0.0, k, part)
        ga = _state_grads(dynamics, alpha, k, part)
        assert g0.abs().max() > 0
        torch.testing.assert_close(ga, math.exp(-alpha * k * DT) * g0, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("dynamics", POINT_MASS)
def test_gradient_decay_of_point_mass_total_acceleration(dynamics):
    alpha, k = 1.5, 4
    g0 = _state_grads(dynamics, 0.0, k, slice(10, 13))
    ga = _state_grads(dynamics, alpha, k, slice(10, 13))
    torch.testing.assert_close(ga, math.exp(-alpha * k * DT) * g0, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_gradients_do_not_change_values(dynamics):
    env, twin = make(dynamics), make(dynamics)
    seq = actions(env)
    with_grad = rollout(env, [seq[0].clone().requires_grad_(True), *seq[1:]], steps=4)
    with torch.no_grad():
        without = rollout(twin, seq, steps=4)
    for a, b in zip(with_grad, without, strict=True):
        assert torch.equal(a["final_state"].detach(), b["final_state"])
        assert torch.equal(a["diff_reward"].detach(), b["diff_reward"])
