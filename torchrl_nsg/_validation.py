"""Argument checks shared by every layer.

Every check raises :class:`ValueError` whose message starts with the name of the offending field,
so that a bad config or constructor argument is refused before any work is done.
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "check_distribution_tensor",
    "check_features",
    "check_in_range",
    "check_int",
    "check_positive",
    "check_probabilities",
    "check_transition_tensor",
    "per_learner",
    "per_learner_view",
]

# Tolerance on row sums of stochastic tensors (float32 inputs are accepted, hence not 1e-12).
STOCHASTIC_ATOL = 1e-6


def check_in_range(
    name: str,
    value: float,
    low: float,
    high: float,
    *,
    low_inclusive: bool = True,
    high_inclusive: bool = True,
) -> float:
    """Refuse ``value`` outside ``[low, high]`` (brackets as given); return it as float."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {value!r}") from None
    lo_ok = v >= low if low_inclusive else v > low
    hi_ok = v <= high if high_inclusive else v < high
    if math.isnan(v) or not (lo_ok and hi_ok):
        lb = "[" if low_inclusive else "("
        hb = "]" if high_inclusive else ")"
        raise ValueError(f"{name}: must lie in {lb}{low}, {high}{hb}, got {value!r}")
    return v


def check_positive(name: str, value: float, *, allow_zero: bool = False) -> float:
    """Refuse a non-positive (or negative when ``allow_zero``) or non-finite number."""
    return check_in_range(
        name, value, 0.0, math.inf, low_inclusive=allow_zero, high_inclusive=False
    )


def check_int(name: str, value: object, low: int, *, strict: bool = True) -> int:
    """Refuse anything but an integer ``>= low`` (bools are refused); return it as int.

    ``strict`` (config fields) accepts only ``int`` objects; otherwise (constructor arguments)
    any integral number, e.g. ``3.0`` or a numpy integer, is accepted."""
    if strict:
        ok = isinstance(value, int) and not isinstance(value, bool) and value >= low
    else:
        try:
            ok = not isinstance(value, bool) and int(value) == value and int(value) >= low
        except (TypeError, ValueError, OverflowError):
            ok = False
    if not ok:
        raise ValueError(f"{name}: must be an integer >= {low}, got {value!r}")
    return int(value)


def per_learner(
    name: str,
    value,
    low: float,
    high: float,
    population_shape: torch.Size,
    *,
    low_inclusive: bool = True,
    high_inclusive: bool = True,
    dtype: torch.dtype = torch.float64,
) -> float | torch.Tensor:
    """A hyper-parameter shared by all learners (a number: returned as float) or one value per
    learner (a sequence or tensor broadcastable to ``population_shape``: returned as a tensor
    ``[*population]``), each value checked against the range as :func:`check_in_range` does
    (the message names ``name[i]``). Per-learner values make a hyper-parameter sweep one
    population (e.g. NTD's β in fig 3.3, λ_w in fig 3.8)."""
    if isinstance(value, int | float) and not isinstance(value, bool):
        return check_in_range(
            name, value, low, high, low_inclusive=low_inclusive, high_inclusive=high_inclusive
        )
    try:
        t = torch.as_tensor(value, dtype=dtype)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(
            f"{name}: expected a number or one number per learner, got {value!r}"
        ) from None
    if t.ndim == 0:
        return check_in_range(
            name, float(t), low, high, low_inclusive=low_inclusive, high_inclusive=high_inclusive
        )
    try:
        t = t.expand(population_shape).clone()
    except RuntimeError:
        raise ValueError(
            f"{name}: shape {tuple(t.shape)} does not broadcast to the population shape "
            f"{tuple(population_shape)}"
        ) from None
    for i, v in enumerate(t.flatten().tolist()):
        check_in_range(
            f"{name}[{i}]", v, low, high, low_inclusive=low_inclusive, high_inclusive=high_inclusive
        )
    return t


def per_learner_view(value: float | torch.Tensor, npop: int, ndim: int) -> float | torch.Tensor:
    """``value`` ready to broadcast against a tensor of ``ndim`` dims whose first ``npop`` are
    the population (a float is returned unchanged)."""
    if not torch.is_tensor(value):
        return value
    return value.reshape(*value.shape[:npop], *([1] * (ndim - npop)))


def _check_finite(name: str, t: torch.Tensor) -> None:
    if not torch.is_tensor(t):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if not torch.is_floating_point(t):
        raise ValueError(f"{name}: expected a floating point tensor, got dtype {t.dtype}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name}: contains NaN or infinite entries")


def check_probabilities(name: str, p: torch.Tensor, *, atol: float = STOCHASTIC_ATOL) -> None:
    """Refuse a tensor whose last dim is not a probability vector (>= 0, sums to 1, finite)."""
    _check_finite(name, p)
    if (p < 0).any():
        raise ValueError(f"{name}: has negative entries (min {p.min().item():.3g})")
    err = (p.sum(-1) - 1).abs().max().item() if p.numel() else 0.0
    if err > atol:
        raise ValueError(f"{name}: rows must sum to 1 over the last dim (max deviation {err:.3g})")


def check_distribution_tensor(name: str, d: torch.Tensor, n_states: int) -> None:
    """Refuse an initial-state distribution of the wrong size or that is not a distribution."""
    _check_finite(name, d)
    if d.ndim < 1 or d.shape[-1] != n_states:
        raise ValueError(
            f"{name}: last dim must be the number of states {n_states}, got {tuple(d.shape)}"
        )
    check_probabilities(name, d)


def check_transition_tensor(name: str, P: torch.Tensor, *, ergodic: bool = True) -> None:
    """Check ``P[..., S, A, S]``: finite, non-negative, rows summing to one, optionally ergodic.

    Ergodicity of the MDP is Assumption 1 of the thesis: the chain is irreducible and aperiodic for
    every policy.  For any policy with full support the support of ``P_pi`` is that of
    ``sum_a P[:, a, :]``, so it suffices to check the chain of the uniform policy (see
    :func:`torchrl_nsg.exact.is_ergodic`).
    """
    if not torch.is_tensor(P) or P.ndim < 3:
        shape = tuple(P.shape) if torch.is_tensor(P) else type(P).__name__
        raise ValueError(f"{name}: expected a tensor [..., S, A, S], got {shape}")
    if P.shape[-1] != P.shape[-3]:
        raise ValueError(f"{name}: first and last dims of [..., S, A, S] differ: {tuple(P.shape)}")
    if P.shape[-1] < 2:
        raise ValueError(f"{name}: needs at least 2 states, got {P.shape[-1]}")
    check_probabilities(name, P)
    if ergodic:
        from torchrl_nsg.exact.markov import is_ergodic

        ok = is_ergodic(P.mean(-2))
        if not bool(ok.all()):
            bad = (~ok).nonzero()[:5].tolist()
            raise ValueError(
                f"{name}: the MDP is not ergodic (irreducible and aperiodic under a full-support "
                f"policy); first failing batch indices: {bad}"
            )


def check_features(name: str, features: torch.Tensor, n_states: int, n_features: int | None = None):
    """Check a feature table ``[..., S, n]``."""
    _check_finite(name, features)
    if features.ndim < 2 or features.shape[-2] != n_states:
        raise ValueError(
            f"{name}: expected shape [..., S={n_states}, n], got {tuple(features.shape)}"
        )
    if n_features is not None and features.shape[-1] != n_features:
        raise ValueError(
            f"{name}: expected {n_features} features in the last dim, got {features.shape[-1]}"
        )
