"""The gain bound of the package's LMS-type recursions (docs/design.md, *Stability options*).

Every stochastic-gradient recursion of the package has the form

    x := x + a·(y − fᵀx)·z,       (one chain; ``f`` the regressor, ``z`` its trace, ``a`` the step)

— NTD's ŵ (Table 3.1: f = ψ_t, z = z_w, a = α_w), extended NTD's B̂ (Fig. 3.9: f = φ(s_t),
z = z_b, a = α_b), the TD(λ) value critics (f = φ(s_t), z = z_v, a = α_v). After the step the
residual on the current sample is (1 − a·fᵀz)·(y − fᵀx): it shrinks only while the per-step
*gain* g = a·fᵀz lies in (0, 2), and for g > 2 the update overshoots by g − 1 times the residual.
The thesis bounds the gain in the mean (α_w = α̃_w / E‖ψ‖, §3.2.5) but not per step, and ψ is
heavy-tailed (the pendulum's peak ‖ψ_t‖ per episode is ~10× its mean), so single steps with
g ≫ 2 occur and ŵ jumps by orders of magnitude (the measurements are in docs/results.md).

``max_gain`` (a deviation from the thesis, off by default) is the normalised-LMS bound: the
step of that learner at that step is a·min(1, max_gain / |g|), so the realised gain never
exceeds ``max_gain`` in magnitude (``max_gain = 1`` zeroes the current residual at most; it
never reverses it). With several chains per learner (``[*pop, *rest]``) the increments are
averaged over the chains and g is the mean of |fᵀz| over them (for z = f this bounds the
largest eigenvalue of the averaged update, Σ_c f_cf_cᵀ / C, by its trace). ``max_gain=None``
leaves the recursion as printed, bit for bit; ``math.inf`` leaves it unchanged too (to rounding)
but records the gains.

:class:`GainMonitor` holds the diagnostics of one bounded recursion: the last step's gain, its
peak since :meth:`GainMonitor.reset` and the share of steps that were capped.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from torchrl_nsg._tracing import tracing
from torchrl_nsg._validation import per_learner

__all__ = ["GainMonitor", "check_max_gain"]


def check_max_gain(
    value: float | torch.Tensor | None, population_shape: torch.Size | tuple = ()
) -> float | torch.Tensor | None:
    """``None`` (the thesis's recursion), a number > 0 (``math.inf``: record, never cap) or one
    such number per learner (a tensor ``[*pop]``), checked naming ``max_gain``."""
    if value is None:
        return None
    if isinstance(value, bool):
        raise ValueError(f"max_gain: expected None or a number > 0, got {value!r}")
    return per_learner(
        "max_gain", value, 0.0, math.inf, torch.Size(population_shape), low_inclusive=False
    )


class GainMonitor(nn.Module):
    """Bounded step and diagnostics of one LMS-type recursion (module docstring).

    Args:
        max_gain: the bound on |a·fᵀz| (> 0; ``math.inf``: never capped), one number or one per
            learner ``[*pop]``.
        population_shape: ``[*pop]``, the learners.
        dtype: of the gains.

    Buffers (in ``state_dict``, so checkpoints keep them): ``gain [*pop]`` the last step's
    uncapped gain a·mean|fᵀz|, ``peak [*pop]`` its largest value since :meth:`reset`,
    ``capped [*pop]`` (long) the number of capped steps and ``steps`` (0-d long) the steps seen
    since :meth:`reset`.

    Examples:
        >>> import torch
        >>> m = GainMonitor(1.0, population_shape=(2,), dtype=torch.float64)
        >>> f = torch.tensor([[1.0, 0.0], [3.0, 4.0]], dtype=torch.float64)
        >>> rate = m.rate(0.1, f, f, npop=1)  # gains 0.1·1 and 0.1·25
        >>> [round(x, 4) for x in rate.tolist()], m.gain.tolist(), m.capped.tolist()
        ([0.1, 0.04], [0.1, 2.5], [0, 1])
        >>> _ = m.rate(0.1, f, f, npop=1)
        >>> m.steps.item(), m.state_dict()["steps"].item(), m.capped_share().tolist()
        (2, 2, [0.0, 1.0])
    """

    #: host-side state, not settings of a compiled graph (torchrl_nsg._compiled)
    _not_graph_settings = ("_a_tensor",)

    def __init__(
        self, max_gain: float, population_shape: torch.Size | tuple = (), dtype=torch.float64
    ) -> None:
        super().__init__()
        pop = torch.Size(population_shape)
        self.max_gain = check_max_gain(max_gain, pop)
        # rate()'s constants as tensors of the gains' dtype (non-persistent buffers: they move
        # with the module and stay out of the state_dict); a Python number costs a wrap per op
        if torch.is_tensor(self.max_gain):  # per learner: a graph input, not a setting
            inv = (1.0 / self.max_gain).to(dtype)
        else:
            inv = torch.tensor(1.0 / self.max_gain, dtype=dtype)
        self.register_buffer("inv_max_gain", inv, persistent=False)
        self.register_buffer("one", torch.ones((), dtype=dtype), persistent=False)
        #: max_gain = 1: g·(1/max_gain) is g itself, bit for bit (no product)
        self.unit = not torch.is_tensor(self.max_gain) and self.max_gain == 1.0
        self.register_buffer("gain", torch.zeros(pop, dtype=dtype))
        self.register_buffer("peak", torch.zeros(pop, dtype=dtype))
        self.register_buffer("capped", torch.zeros(pop, dtype=torch.long))
        self.register_buffer("steps", torch.zeros((), dtype=torch.long))
        self._a_tensor = None  # (a, dtype, a as a 0-d tensor) of the last number ``a``

    def extra_repr(self) -> str:
        per = torch.is_tensor(self.max_gain)
        return f"max_gain={'per learner' if per else self.max_gain}"

    def rate(
        self, a: float | torch.Tensor, f: torch.Tensor, z: torch.Tensor, npop: int
    ) -> torch.Tensor:
        """The bounded step a·min(1, max_gain/g) ``[*pop]`` for the step a (a number or
        ``[*pop]``), the regressor ``f`` and trace ``z`` ``[*pop, *rest, e]``; records g.

        Computed as a / max(1, g·(1/max_gain)); for a number ``a`` as
        max(1, g·(1/max_gain))⁻¹·a (Python's ``a / tensor``)."""
        b, dd = self._buffers, self.__dict__
        number = not torch.is_tensor(a)
        at = a
        traced = tracing()
        if number and not traced:  # the number as a tensor (the same product, no wrap per op)
            cached = dd["_a_tensor"]
            if cached is None or cached[0] != a or cached[1] is not b["gain"].dtype:
                cached = dd["_a_tensor"] = (
                    a,
                    b["gain"].dtype,
                    torch.tensor(a, dtype=b["gain"].dtype),
                )
            at = cached[2]
        g = torch.linalg.vecdot(f, z).abs_()
        if g.ndim > npop:
            g = g.flatten(npop).mean(-1)
        g = torch.mul(g, at, out=b["gain"])
        torch.maximum(b["peak"], g, out=b["peak"])
        over = g if dd["unit"] else g * b["inv_max_gain"]
        b["capped"].add_(torch.gt(over, b["one"]))
        b["steps"].add_(1)
        over = torch.clamp_min(over, 1.0) if dd["unit"] else over.clamp_min_(1.0)
        if number:
            return over.reciprocal_().mul_(at)
        return torch.div(a, over, out=over)

    def reset(self) -> None:
        """Restart the peak and the capped share (e.g. at an episode's start)."""
        self.peak.zero_()
        self.capped.zero_()
        self.steps.zero_()

    def capped_share(self) -> torch.Tensor:
        """Share of the steps since :meth:`reset` whose gain was capped ``[*pop]`` (NaN
        before any)."""
        n = self.steps
        share = self.capped.to(self.gain.dtype) / n.clamp_min(1)
        return torch.where(n > 0, share, math.nan)

    def outputs(self, prefix: str = "") -> dict[str, torch.Tensor]:
        """``{prefix}gain``, ``{prefix}gain_peak``, ``{prefix}capped_share`` ``[*pop]``."""
        return {
            f"{prefix}gain": self.gain.clone(),
            f"{prefix}gain_peak": self.peak.clone(),
            f"{prefix}capped_share": self.capped_share(),
        }
