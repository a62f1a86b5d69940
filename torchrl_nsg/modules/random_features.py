"""Random Fourier features (Rahimi & Recht 2007): a fixed feature map of a continuous observation
for the package's linear critics (docs/design.md, *Layers*)."""

from __future__ import annotations

import math

import torch
from torch import nn

from torchrl_nsg._validation import check_int, check_positive

__all__ = ["RandomFourierFeatures"]


class RandomFourierFeatures(nn.Module):
    """φ(s) = [1, √(2/D) cos(W (s / scale) + c)] ``[*batch, D + 1]`` for ``s [*batch, k]``,
    W ``[D, k]`` ~ N(0, 1/σ²), c ``[D]`` ~ U[0, 2π) drawn from ``generator`` (fixed buffers;
    Rahimi & Recht's approximation of a Gaussian kernel of width σ). ``n_features = 0``: the
    raw (scaled) observation with a constant, ``[*batch, k + 1]``.

    The feature map of the deep-policy benchmark's linear critics (the TD(λ) value critic of the
    NTD pair, the LSD critic's basis of the γ-free pair): the thesis's critics are linear in
    their parameters, and fixed random features give them a smooth basis on a continuous
    observation without a grid (:class:`NormalizedRBF` is the pendulum's grid basis).

    Args:
        n_in: observation size k.
        n_features: D (0: the raw scaled observation).
        bandwidth: σ, in units of the scaled observation.
        scale: per-component divisor of the observation (``None``: 1 each).
        generator: source of W and c (seed it for reproducible features).

    Example:
        >>> import torch
        >>> from torchrl_nsg.modules import RandomFourierFeatures
        >>> phi = RandomFourierFeatures(4, 8, generator=torch.Generator().manual_seed(0))
        >>> phi(torch.zeros(3, 4)).shape, phi.n_out
        (torch.Size([3, 9]), 9)
    """

    def __init__(
        self,
        n_in: int,
        n_features: int,
        *,
        bandwidth: float = 1.0,
        scale: list[float] | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        check_int("n_in", n_in, 1, strict=False)
        check_int("n_features", n_features, 0, strict=False)
        check_positive("bandwidth", bandwidth)
        s = torch.ones(n_in) if not scale else torch.as_tensor(scale, dtype=torch.float32)
        if s.shape != (n_in,):
            raise ValueError(f"scale: expected {n_in} entries, got {tuple(s.shape)}")
        self.register_buffer("scale", s)
        self.register_buffer("W", torch.randn(n_features, n_in, generator=generator) / bandwidth)
        self.register_buffer("c", torch.rand(n_features, generator=generator) * (2 * math.pi))
        self.n_out = (n_features if n_features else n_in) + 1

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.to(self.W.dtype) / self.scale
        if self.W.shape[0]:
            x = math.sqrt(2.0 / self.W.shape[0]) * torch.cos(x @ self.W.T + self.c)
        return torch.cat([torch.ones_like(x[..., :1]), x], -1)
