"""SHA2C: short-horizon asymmetric actor-critic (the DiffAero paper, eq. (5); SPEC.md 9.2).

The actor is trained exactly as in SHAC through ``diff_reward`` (R_ctrl = −ℓ), but the terminal
value comes from the **online** asymmetric critic ``V_φ`` on the privileged ``final_state`` and is
**subtracted** (the critic estimates the discounted non-differentiable reward R_goal, where
higher is better): ``L −= g γ V_φ(final_state)`` at truncations and at the rollout end, never at
terminations; the gradient flows through ``final_state`` into the dynamics, and the critic's own
parameters get nothing from the actor loss. The critic is an MLP [256, 128] on the privileged
state (the global state for multi-agent envs, with the team reward), regressed onto TD(λ)
targets of the reward with ``V⁺ = V_φ(final_state)`` from rollout time; there is no target
critic, and the critic gradient is clipped at 10.
"""

from __future__ import annotations

from dataclasses import dataclass

from diffaero_envs.learners.shac import SHAC, SHACConfig


@dataclass(frozen=True)
class SHA2CConfig(SHACConfig):
    """SHA2C options: SHAC's, with the SHA2C defaults of SPEC.md 9.2.

    The critic always reads the privileged state (``centralized_critic`` is implied).
    """

    critic_grad_clip: float | None = 10.0
    target_tau: float | None = None
    value_scale: float = 1.0
    centralized_critic: bool = True


class SHA2C(SHAC):
    """Short-horizon asymmetric actor-critic: SHAC's actor with a privileged-state critic.

    Args:
        env: a batched vector env with ``info["state"]`` / ``info["final_state"]``.
        config: a :class:`SHA2CConfig`.
        **overrides: config fields to replace.

    """

    config_cls = SHA2CConfig
    asymmetric = True
