"""Networks of the differentiable learners (SPEC.md 9.1).

A :class:`Network` is an observation encoder followed by an MLP head. Encoders:

* ``"mlp"``: state ⊕ flattened perception, no learned layers (the head is the MLP);
* ``"cnn"``: residual CNN on the perception image ⊕ state;
* ``"rnn"``: GRU(512) on state ⊕ flattened perception;
* ``"rcnn"``: CNN features ⊕ state → GRU(512).

Observations are a tensor ``[*lead, D]`` or a dict ``{"state": [*lead, D], "perception":
[*lead, 1, H, W]}`` with any leading shape (``[N]`` single-agent, ``[N, A]`` multi-agent with a
parameter-shared network). Recurrent networks hold their hidden state ``[*lead, 512]`` in the
module (zeros initially); :meth:`Network.reset_hidden` zeroes the rows of finished envs and
:meth:`Network.detach_hidden` cuts the graph between rollouts. :meth:`Network.step` is the pure
form ``(obs, hidden) -> (out, new_hidden)`` used by the critic's minibatch pass.
"""

from __future__ import annotations

import contextlib
import math
import types
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import torch
import torch.nn.functional as F  # noqa: N812
from gymnasium import spaces
from torch import Tensor, nn

Obs = Tensor | dict[str, Tensor]

ENCODERS = ("mlp", "cnn", "rnn", "rcnn")
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
TANH_EPS = 1e-8  # inside log(1 − tanh²x + ε) of the tanh-Gaussian log-prob (SPEC.md 9.1)
LOG_2PI = math.log(2.0 * math.pi)


# ----------------------------------------------------------------------------------------------
# observation layout
# ----------------------------------------------------------------------------------------------
class ObsLayout:
    """Shapes of one agent's observation: a state vector and an optional 1-channel image.

    Args:
        space: a ``Box`` with shape ``(D,)`` or a ``Dict`` with ``"state"`` ``(D,)`` and
            optionally ``"perception"`` ``(1, H, W)`` (or ``(H, W)``).

    """

    def __init__(self, space: spaces.Space) -> None:
        if isinstance(space, spaces.Dict):
            unknown = set(space.spaces) - {"state", "perception"}
            if "state" not in space.spaces or unknown:
                raise ValueError(
                    f"dict observations need a 'state' key and optionally 'perception'; got "
                    f"keys {sorted(space.spaces)}"
                )
            self.state_dim = _flat_dim(space["state"])
            image = space.spaces.get("perception")
            self.image_shape = None if image is None else _image_shape(image)
        elif isinstance(space, spaces.Box) and len(space.shape) >= 1:
            self.state_dim, self.image_shape = int(space.shape[-1]), None
        else:
            raise ValueError(
                f"observation space must be a Box (..., D) or a Dict(state, perception), "
                f"got {space}"
            )
        self.is_dict = isinstance(space, spaces.Dict)

    @property
    def image_dim(self) -> int:
        """Number of pixels of the image (0 without perception)."""
        return 0 if self.image_shape is None else self.image_shape[0] * self.image_shape[1]

    def split(self, obs: Obs) -> tuple[Tensor, Tensor | None, tuple[int, ...]]:
        """``(state [B, D], image [B, 1, H, W] | None, lead)`` with the leading dims flattened."""
        if isinstance(obs, dict):
            state, image = obs["state"], obs.get("perception")
        else:
            state, image = obs, None
        lead = tuple(state.shape[:-1])
        state = state.reshape(-1, state.shape[-1])
        if image is not None:
            image = image.reshape(-1, 1, *self.image_shape)
        return state, image, lead


def _flat_dim(space: spaces.Space) -> int:
    if not isinstance(space, spaces.Box) or len(space.shape) < 1:
        raise ValueError(f"the 'state' observation must be a Box (..., D), got {space}")
    return int(space.shape[-1])


def _image_shape(space: spaces.Space) -> tuple[int, int]:
    shape = tuple(space.shape)
    if len(shape) >= 3 and shape[-3] == 1:
        return shape[-2], shape[-1]
    if len(shape) == 2:
        return shape[0], shape[1]
    raise ValueError(f"'perception' must be a (..., 1, H, W) or (H, W) Box, got shape {shape}")


# ----------------------------------------------------------------------------------------------
# building blocks
# ----------------------------------------------------------------------------------------------
class MLPHead(nn.Module):
    """Linear → LayerNorm → ELU per hidden width, then a final Linear (SPEC.md 9.1).

    Orthogonal init with gain √2 on hidden layers and ``out_gain`` (0.01) on the output; zero
    biases.
    """

    def __init__(
        self,
        in_dim: int,
        hidden_sizes: Sequence[int],
        out_dim: int,
        generator: torch.Generator | None = None,
        out_gain: float = 0.01,
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = in_dim
        for h in hidden_sizes:
            linear = nn.Linear(width, h)
            _orthogonal(linear, math.sqrt(2.0), generator)
            layers += [linear, nn.LayerNorm(h), nn.ELU()]
            width = h
        out = nn.Linear(width, out_dim)
        _orthogonal(out, out_gain, generator)
        layers.append(out)
        self.layers = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        """``[B, in_dim] -> [B, out_dim]``."""
        return self.layers(x)


def _orthogonal(linear: nn.Linear, gain: float, generator: torch.Generator | None) -> None:
    nn.init.orthogonal_(linear.weight, gain=gain, generator=generator)
    nn.init.zeros_(linear.bias)


def _default_init(module: nn.Module, generator: torch.Generator | None) -> None:
    """PyTorch's default init of conv and GRU layers, drawn from ``generator``."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_uniform_(m.weight, a=math.sqrt(5.0), generator=generator)
        elif isinstance(m, nn.GRUCell):
            bound = 1.0 / math.sqrt(m.hidden_size)
            for p in m.parameters():
                nn.init.uniform_(p, -bound, bound, generator=generator)


class ResidualBlock(nn.Module):
    """conv3×3(stride) → ELU → conv3×3, plus a skip (1×1 conv when the shape changes), → ELU."""

    def __init__(self, in_ch: int, out_ch: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, padding=1, bias=False)
        changes = stride > 1 or in_ch != out_ch
        self.skip = nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False) if changes else None

    def forward(self, x: Tensor) -> Tensor:
        """``[B, in_ch, H, W] -> [B, out_ch, H/stride, W/stride]``."""
        y = self.conv2(F.elu(self.conv1(x)))
        return F.elu(y + (x if self.skip is None else self.skip(x)))


CNN_BLOCKS = ((1, 8, 1), (8, 16, 2), (16, 8, 1), (8, 8, 2))  # (in, out, stride), SPEC.md 9.1


class ResidualCNN(nn.Module):
    """The residual CNN of SPEC.md 9.1: image ``[B, 1, H, W]`` -> features ``[B, 8⌈H/4⌉⌈W/4⌉]``.

    The image is zero-padded, centred, to multiples of 4 (9×16 -> 12×16: 1 row on top, 2 below).
    """

    def __init__(self, image_shape: tuple[int, int]) -> None:
        super().__init__()
        h, w = image_shape
        ph, pw = (-h) % 4, (-w) % 4
        self.pad = (pw // 2, pw - pw // 2, ph // 2, ph - ph // 2)  # left, right, top, bottom
        self.blocks = nn.Sequential(*(ResidualBlock(i, o, s) for i, o, s in CNN_BLOCKS))
        self.out_dim = 8 * ((h + ph) // 4) * ((w + pw) // 4)

    def forward(self, image: Tensor) -> Tensor:
        """``[B, 1, H, W] -> [B, out_dim]``."""
        return self.blocks(F.pad(image, self.pad)).flatten(1)


# ----------------------------------------------------------------------------------------------
# encoders
# ----------------------------------------------------------------------------------------------
class Encoder(nn.Module):
    """Observation -> features ``[B, out_dim]``; recurrent encoders also map a hidden state.

    Args:
        layout: the observation layout.
        kind: one of :data:`ENCODERS`.
        rnn_hidden: GRU width of ``"rnn"`` / ``"rcnn"``.

    """

    def __init__(self, layout: ObsLayout, kind: str = "mlp", rnn_hidden: int = 512) -> None:
        super().__init__()
        if kind not in ENCODERS:
            raise ValueError(f"encoder must be one of {ENCODERS}, got {kind!r}")
        if kind in ("cnn", "rcnn") and layout.image_shape is None:
            raise ValueError(f"encoder {kind!r} needs a 'perception' image in the observation")
        self.layout, self.kind = layout, kind
        self.cnn = ResidualCNN(layout.image_shape) if kind in ("cnn", "rcnn") else None
        flat = layout.state_dim + (self.cnn.out_dim if self.cnn else layout.image_dim)
        self.gru = nn.GRUCell(flat, rnn_hidden) if kind in ("rnn", "rcnn") else None
        self.hidden_size = rnn_hidden if self.gru is not None else 0
        self.out_dim = rnn_hidden if self.gru is not None else flat

    @property
    def recurrent(self) -> bool:
        """Whether the encoder carries a hidden state."""
        return self.gru is not None

    def forward(
        self, state: Tensor, image: Tensor | None, hidden: Tensor | None
    ) -> tuple[Tensor, Tensor | None]:
        """``(state [B, D], image [B, 1, H, W] | None, hidden [B, 512] | None)`` -> features."""
        if image is None:
            x = state
        elif self.cnn is not None:
            x = torch.cat([self.cnn(image), state], dim=-1)
        else:
            x = torch.cat([state, image.flatten(1)], dim=-1)
        if self.gru is None:
            return x, None
        h = self.gru(x, hidden)
        return h, h


class Normalizer(nn.Module):
    """Running mean/variance normalization of the state vector (off by default, SPEC.md 9).

    ``update`` merges a batch with the parallel-variance formula; with ``reduce`` (a function
    summing a tensor over distributed ranks) every rank ends with identical statistics.
    """

    def __init__(self, dim: int, clip: float = 10.0, eps: float = 1e-8) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.zeros(()))
        self.clip, self.eps = clip, eps

    @torch.no_grad()
    def update(self, x: Tensor, reduce: Any = None) -> None:
        """Merge the rows of ``x`` ``[..., dim]`` into the statistics."""
        x = x.detach().reshape(-1, x.shape[-1]).to(self.mean.dtype)
        n = torch.full((), float(x.shape[0]), dtype=self.mean.dtype, device=x.device)
        total = x.sum(0)
        if reduce is not None:
            n, total = reduce(n), reduce(total)
        mean = total / n
        m2 = ((x - mean) ** 2).sum(0)
        if reduce is not None:
            m2 = reduce(m2)
        count = self.count + n
        delta = mean - self.mean
        new_mean = self.mean + delta * n / count
        m2_all = self.var * self.count + m2 + delta**2 * self.count * n / count
        self.mean.copy_(new_mean)
        self.var.copy_(m2_all / count)
        self.count.copy_(count)

    def forward(self, x: Tensor) -> Tensor:
        """``(x − mean) / sqrt(var + eps)``, clipped to ±``clip``."""
        y = (x - self.mean) / torch.sqrt(self.var + self.eps)
        return y.clamp(-self.clip, self.clip)


class Network(nn.Module):
    """Encoder → MLP head, with the hidden state of recurrent encoders held in the module.

    Args:
        space: one agent's observation space (or the privileged-state ``Box`` for critics).
        out_dim: output width.
        encoder: one of :data:`ENCODERS`.
        hidden_sizes: MLP head widths.
        rnn_hidden: GRU width.
        normalizer: optional shared :class:`Normalizer` of the state vector.
        generator: generator of the initial weights.
        out_gain: orthogonal gain of the output layer.

    """

    def __init__(
        self,
        space: spaces.Space,
        out_dim: int,
        encoder: str = "mlp",
        hidden_sizes: Sequence[int] = (256, 128),
        rnn_hidden: int = 512,
        normalizer: Normalizer | None = None,
        generator: torch.Generator | None = None,
        out_gain: float = 0.01,
    ) -> None:
        super().__init__()
        self.layout = ObsLayout(space)
        # Layer constructors draw their default init from the global RNG; every weight is
        # re-drawn from ``generator`` below, so the user's global RNG state is restored.
        with torch.random.fork_rng(devices=[]):
            self.encoder = Encoder(self.layout, encoder, rnn_hidden)
            _default_init(self.encoder, generator)
            self.head = MLPHead(self.encoder.out_dim, hidden_sizes, out_dim, generator, out_gain)
        self.normalizer = normalizer
        self.out_dim = out_dim
        self.hidden: Tensor | None = None  # [*lead, rnn_hidden] for recurrent encoders
        self._compiled: Callable[..., tuple[Tensor, Tensor | None]] | None = None

    @property
    def recurrent(self) -> bool:
        """Whether this network has a hidden state."""
        return self.encoder.recurrent

    @property
    def compiled(self) -> bool:
        """Whether :meth:`step` runs the graph of :meth:`compile_step`."""
        return self._compiled is not None

    def compile_step(self) -> None:
        """Run :meth:`step` (and so ``forward``) as one ``torch.compile`` d graph.

        The forward is one fused graph and its backward one AOTAutograd graph: a single
        autograd node per call instead of one per layer op. Dynamo caches graphs per code
        object, so every network compiles a private copy of the step's closure: the actor,
        the critic and the target critic (same class, same code) each get their own cache and
        never evict each other's graphs (about one graph per batch shape and grad mode).
        Copies of the module (``copy.deepcopy``, pickling) run eagerly.
        """

        def pure_step(obs: Obs, hidden: Tensor | None) -> tuple[Tensor, Tensor | None]:
            return self._step(obs, hidden)

        code = pure_step.__code__.replace()  # a new code object: a cache of its own
        private = types.FunctionType(code, pure_step.__globals__, "pure_step", None,
                                     pure_step.__closure__)  # fmt: skip
        self._compiled = torch.compile(private, dynamic=False)

    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()
        return {**state, "_compiled": None}  # a compiled closure belongs to this instance

    def step(self, obs: Obs, hidden: Tensor | None) -> tuple[Tensor, Tensor | None]:
        """Pure form: ``(obs [*lead, ...], hidden [*lead, H] | None)`` -> ``(out, hidden')``.

        ``hidden=None`` means zeros (the start of an episode).
        """
        if self._compiled is not None:
            return self._compiled(obs, hidden)
        return self._step(obs, hidden)

    def _step(self, obs: Obs, hidden: Tensor | None) -> tuple[Tensor, Tensor | None]:
        state, image, lead = self.layout.split(obs)
        if self.normalizer is not None:
            state = self.normalizer(state)
        h = None if hidden is None else hidden.reshape(-1, hidden.shape[-1])
        features, h = self.encoder(state, image, h)
        out = self.head(features).reshape(*lead, self.out_dim)
        return out, (None if h is None else h.reshape(*lead, h.shape[-1]))

    def forward(self, obs: Obs) -> Tensor:
        """Stateful form: uses and advances the held hidden state of recurrent networks."""
        if not self.recurrent:
            return self.step(obs, None)[0]
        out, self.hidden = self.step(obs, self.current_hidden(obs))
        return out

    def current_hidden(self, obs: Obs) -> Tensor | None:
        """The held hidden state, or zeros if none is held for this batch shape."""
        if not self.recurrent:
            return None
        state = obs["state"] if isinstance(obs, dict) else obs
        shape = (*state.shape[:-1], self.encoder.hidden_size)
        if self.hidden is None or tuple(self.hidden.shape) != shape:
            return state.new_zeros(shape)
        return self.hidden

    def reset_hidden(self, mask: Tensor | None = None) -> None:
        """Zero the hidden state of the envs in ``mask`` ``[N]`` (all when ``None``)."""
        if self.hidden is None:
            return
        if mask is None:
            self.hidden = None
            return
        m = mask.reshape(*mask.shape, *([1] * (self.hidden.ndim - mask.ndim)))
        self.hidden = torch.where(m, torch.zeros_like(self.hidden), self.hidden)

    def detach_hidden(self) -> None:
        """Cut the graph through the hidden state (between rollouts)."""
        if self.hidden is not None:
            self.hidden = self.hidden.detach()


def recurrent_networks(*modules: nn.Module) -> list[Network]:
    """The recurrent :class:`Network` s inside ``modules``."""
    return [m for mod in modules for m in mod.modules() if isinstance(m, Network) and m.recurrent]


@contextlib.contextmanager
def hidden_scope(*modules: nn.Module) -> Iterator[None]:
    """Run with fresh hidden states, restoring the held ones afterwards (for evaluation)."""
    nets = recurrent_networks(*modules)
    saved = [n.hidden for n in nets]
    for n in nets:
        n.hidden = None
    try:
        yield
    finally:
        for n, h in zip(nets, saved, strict=True):
            n.hidden = h


# ----------------------------------------------------------------------------------------------
# actors and critics
# ----------------------------------------------------------------------------------------------
def gaussian_entropy(log_std: Tensor) -> Tensor:
    """Entropy of the pre-tanh diagonal Gaussian, summed over the last axis."""
    return (0.5 + 0.5 * LOG_2PI + log_std).sum(-1)


def tanh_gaussian_log_prob(x: Tensor, mean: Tensor, log_std: Tensor) -> Tensor:
    """``Σ [log N(x; μ, σ) − log(1 − tanh²x + 1e−8)]`` over the last axis (SPEC.md 9.1)."""
    z = (x - mean) * torch.exp(-log_std)
    normal = -0.5 * z * z - log_std - 0.5 * LOG_2PI
    return (normal - torch.log(1.0 - torch.tanh(x) ** 2 + TANH_EPS)).sum(-1)


class Actor(nn.Module):
    """Deterministic (``tanh(net(o))``) or tanh-Gaussian actor (SPEC.md 9.1).

    ``forward`` is the deterministic test-mode path, ``tanh(μ)``: this module is the ``policy``
    of the learners (observation -> normalized action), usable for evaluation and export.
    :meth:`sample` draws the reparameterized training action.

    The stochastic actor has a state-independent ``log_std_raw`` (init 0) with
    ``log σ = −5 + 3.5 (tanh(log_std_raw) + 1)`` in [−5, 2] (init −1.5).
    """

    def __init__(self, net: Network, stochastic: bool) -> None:
        super().__init__()
        self.net = net
        self.stochastic = stochastic
        self.log_std_raw = nn.Parameter(torch.zeros(net.out_dim)) if stochastic else None

    @property
    def log_std(self) -> Tensor | None:
        """``log σ`` per action dimension (``None`` for a deterministic actor)."""
        if self.log_std_raw is None:
            return None
        half = 0.5 * (LOG_STD_MAX - LOG_STD_MIN)
        return LOG_STD_MIN + half * (torch.tanh(self.log_std_raw) + 1.0)

    def forward(self, obs: Obs) -> Tensor:
        """Deterministic normalized action ``tanh(μ)`` in (−1, 1)."""
        return torch.tanh(self.net(obs))

    def sample(
        self, obs: Obs, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor | None]:
        """Training action and entropy ``[*lead]`` (``None`` for a deterministic actor).

        The stochastic action is ``tanh(μ + σ ε)`` with ``ε`` drawn from ``generator``.
        """
        mean = self.net(obs)
        if not self.stochastic:
            return torch.tanh(mean), None
        log_std = self.log_std
        eps = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        x = mean + torch.exp(log_std) * eps
        return torch.tanh(x), gaussian_entropy(log_std).expand(mean.shape[:-1])


class Critic(nn.Module):
    """State-value critic ``V`` with a scalar output ``[*lead]``."""

    def __init__(self, net: Network) -> None:
        super().__init__()
        self.net = net

    def forward(self, obs: Obs) -> Tensor:
        """Value of ``obs`` (stateful for recurrent critics)."""
        return self.net(obs).squeeze(-1)

    def step(self, obs: Obs, hidden: Tensor | None) -> tuple[Tensor, Tensor | None]:
        """Pure form ``(obs, hidden) -> (value, hidden')``."""
        value, h = self.net.step(obs, hidden)
        return value.squeeze(-1), h
