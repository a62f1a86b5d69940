"""Normalized radial basis functions on the pendulum's state (thesis §3.2.5, Doya 2000).

The pendulum's state value is "implemented by normalized radial basis function (RBF) network
(Doya, 2000)" with grids such as [15 × 15], [5 × 5] (the "improper" setup of fig 3.11) and
[3 × 3]. Doya's normalized Gaussian network is

    a_k(s) = exp(−‖S (s − c_k)‖²),     b_k(s) = a_k(s) / Σ_j a_j(s),

with a diagonal scaling S = diag(1/w_x, 1/w_v). The features b_k are positive and sum to 1.

**Grid (our reading; the thesis gives only the grid sizes and "15 × 15 RBFs about x ∈ (−π, π]
and ẋ ∈ [−15, 15]", §3.2.5).** The state is ``s = [x, ẋ]`` with the angle x periodic and
ẋ ∈ [−v_max, v_max], v_max = 15:

* angle: ``n_x`` centers spaced ``Δx = 2π/n_x`` around the circle, ``c_i = Δx (i − ⌊(n_x − 1)/2⌋)``
  for ``i = 0 … n_x − 1``, all in (−π, π] and one at the upright position x = 0; the distance
  is wrapped, ``x − c ↦ ((x − c + π) mod 2π) − π``, so the features are 2π-periodic and
  continuous in x;
* velocity: ``n_v`` centers ``linspace(−15, 15, n_v)`` (the grid's edges are centers), spacing
  ``Δv = 30/(n_v − 1)``;
* widths = grid spacing: ``w_x = Δx``, ``w_v = Δv`` (neighbouring Gaussians cross half-way
  between their centers at exp(−1/4) of their peak).

Feature ``k = i_x · n_v + i_v`` (angle-major). b is computed as a softmax of −‖S (s − c_k)‖², which
stays exact when every a_k underflows (states far outside the velocity range).

Shapes: ``state [*batch, 2]`` → ``features [*batch, n_x · n_v]``. The observation
``[ẋ, sin x, cos x]`` of the pendulum is mapped back with :func:`state_from_observation`
(x = atan2(sin x, cos x)).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from torchrl_nsg._tracing import tracing
from torchrl_nsg._validation import check_float_dtype, check_positive

__all__ = ["NormalizedRBF", "state_from_observation"]


def state_from_observation(observation: torch.Tensor) -> torch.Tensor:
    """``[ẋ, sin x, cos x] [*batch, 3]`` → state ``[x, ẋ] [*batch, 2]`` with x = atan2(sin, cos)
    ∈ (−π, π]."""
    if not torch.is_tensor(observation) or observation.ndim < 1 or observation.shape[-1] != 3:
        shape = tuple(observation.shape) if torch.is_tensor(observation) else observation
        raise ValueError(
            f"observation: expected a tensor [*batch, 3] = [ẋ, sin x, cos x], got {shape}"
        )
    x = torch.atan2(observation[..., 1], observation[..., 2])
    return torch.stack([x, observation[..., 0]], -1)


class NormalizedRBF(nn.Module):
    """Doya's normalized Gaussian network on a periodic-angle × velocity grid (see module doc).

    Args:
        grid: ``(n_x, n_v)`` centers in angle and velocity, each >= 2 (e.g. (15, 15), (5, 5)).
        v_max: velocity range [−v_max, v_max] of the centers (15 in the thesis's setting).
        dtype: dtype of the centers and features (float64 by default).

    ``forward(state [*batch, 2]) -> [*batch, n_features]``; :meth:`from_observation` takes the
    observation ``[*batch, 3]`` instead. Buffers: ``centers [n_features, 2]`` (x, ẋ),
    ``widths [2]``.

    Non-finite inputs: both are the per-step feature maps of the critics (called inside
    ``step`` on :func:`~torchrl_nsg.training.run_online`'s path), so they read nothing back to
    check their input. A state with a NaN or infinite entry gives a row of NaN features for
    that state only (never finite wrong numbers; the other rows are unchanged, bit for bit),
    which the losses and the runner contain to its learner (flagged ``diverged``). The
    TorchRL face that feeds them, a value critic's ``update`` on a collected slice, refuses
    such an observation with a ValueError naming its key. A wrong shape is always refused
    (naming ``state`` or ``observation``).

    Examples:
        >>> import torch
        >>> from torchrl_nsg.modules import NormalizedRBF
        >>> rbf = NormalizedRBF((5, 5))  # 25 features
        >>> state = torch.tensor([[3.1416, 0.0], [0.0, 2.0]], dtype=torch.float64)  # [x, ẋ]
        >>> phi = rbf(state)
        >>> phi.shape, [round(s, 4) for s in phi.sum(-1).tolist()], phi.argmax(-1).tolist()
        (torch.Size([2, 25]), [1.0, 1.0], [2, 12])
    """

    def __init__(
        self,
        grid: Sequence[int] = (15, 15),
        *,
        v_max: float = 15.0,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        super().__init__()
        try:
            n_x, n_v = (int(g) for g in grid)
            ok = all(int(g) == g for g in grid)
        except (TypeError, ValueError):
            ok = False
        if not ok or n_x < 2 or n_v < 2:
            raise ValueError(f"grid: expected two integers (n_x, n_v), each >= 2, got {grid!r}")
        self.v_max = check_positive("v_max", v_max)
        check_float_dtype("dtype", dtype)
        self.grid = (n_x, n_v)
        self.n_features = n_x * n_v
        dx = 2 * math.pi / n_x
        dv = 2 * self.v_max / (n_v - 1)
        cx = dx * (torch.arange(n_x, dtype=torch.float64) - (n_x - 1) // 2)
        cv = torch.linspace(-self.v_max, self.v_max, n_v, dtype=torch.float64)
        centers = torch.stack(torch.meshgrid(cx, cv, indexing="ij"), -1).reshape(-1, 2)
        self.register_buffer("centers", centers.to(dtype))
        self.register_buffer("widths", torch.tensor([dx, dv], dtype=dtype))
        self.__dict__["_axes_of"] = None

    def log_activations(self, state: torch.Tensor) -> torch.Tensor:
        """ln a_k(s) = −((x − c_x)_wrapped / w_x)² − ((ẋ − c_v)/w_v)² ``[*batch, n_features]``."""
        if not torch.is_tensor(state) or state.ndim < 1 or state.shape[-1] != 2:
            shape = tuple(state.shape) if torch.is_tensor(state) else state
            raise ValueError(f"state: expected a tensor [*batch, 2] = [x, ẋ], got {shape}")
        s = state.to(self.centers.dtype)
        return self._log_activations(s[..., 0], s[..., 1])

    def _log_activations(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """:meth:`log_activations` of the angles and velocities ``x, v [*batch]`` (centers'
        dtype). The exponent is a sum of an angle term and a velocity term, so each term is
        computed on its grid axis (``[*batch, n_x]``, ``[*batch, n_v]``) and the two are
        combined on the grid by one broadcast subtraction: the same operations on the same
        numbers as on the ``[*batch, n_x · n_v]`` grid, bit for bit, with n_x + n_v instead of
        n_x · n_v evaluations of each."""
        cx, cv = self._axes()
        w = self.widths
        dx = torch.remainder((x.unsqueeze(-1) - cx).add_(math.pi), 2 * math.pi).sub_(math.pi)
        lx = dx.div_(w[0]).square_().neg_()  # [*batch, n_x]
        lv = (v.unsqueeze(-1) - cv).div_(w[1]).square_()  # [*batch, n_v]
        return (lx.unsqueeze(-1) - lv.unsqueeze(-2)).flatten(-2)

    def _axes(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The grid's axes ``(c_x [n_x], c_v [n_v])``: views into ``centers``, made again only
        when ``centers`` is replaced or modified (``.to()``, ``load_state_dict``)."""
        c = self.centers
        if tracing():  # traced: no cache (its checks read the host)
            grid = c.reshape(*self.grid, 2)
            return grid[:, 0, 0], grid[0, :, 1]
        cached = self.__dict__["_axes_of"]
        if cached is None or cached[0] is not c or cached[1] != c._version:
            grid = c.reshape(*self.grid, 2)
            cached = (c, c._version, grid[:, 0, 0], grid[0, :, 1])
            self.__dict__["_axes_of"] = cached
        return cached[2], cached[3]

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """b(s) ``[*batch, n_features]``, positive, summing to 1 over the last dim."""
        return torch.softmax(self.log_activations(state), -1)

    def from_observation(self, observation: torch.Tensor) -> torch.Tensor:
        """b(s) for the observation ``[ẋ, sin x, cos x] [*batch, 3]`` (x = atan2(sin x, cos x),
        as :func:`state_from_observation`)."""
        if not torch.is_tensor(observation) or observation.ndim < 1 or observation.shape[-1] != 3:
            state_from_observation(observation)  # raises, naming the field
        dtype = self.centers.dtype
        x = torch.atan2(observation[..., 1], observation[..., 2]).to(dtype)
        return torch.softmax(self._log_activations(x, observation[..., 0].to(dtype)), -1)

    def extra_repr(self) -> str:
        return f"grid={self.grid}, v_max={self.v_max}"
