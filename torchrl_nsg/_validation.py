"""Argument checks shared by every layer.

Every check raises :class:`ValueError` whose message starts with the name of the offending field,
so that a bad config or constructor argument is refused before any work is done.

This is the base every layer imports: it imports nothing from the package except the pure-torch
support routines of :mod:`torchrl_nsg._markov_base` (tested in tests/test_bad_inputs.py).
"""

from __future__ import annotations

import contextvars
import functools
import inspect
import math
import warnings
from collections.abc import Callable, Iterable, Sequence
from typing import Any, TypeVar

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_nsg._markov_base import is_ergodic

__all__ = [
    "STOCHASTIC_ATOL",
    "UNSET",
    "check_action_index",
    "check_action_tensor",
    "check_batch_broadcast",
    "check_choice",
    "check_distribution_tensor",
    "check_features",
    "check_finite_tensor",
    "check_float_dtype",
    "check_in_range",
    "check_int",
    "check_ints",
    "check_list",
    "check_nonnegative_matrix",
    "check_policy_tensor",
    "check_positive",
    "check_probabilities",
    "check_shape",
    "check_slice",
    "check_stochastic_matrix",
    "check_tensordict",
    "check_transition_tensor",
    "checked",
    "initial_tensor",
    "per_learner",
    "per_learner_view",
    "renamed",
    "tensordict_entry",
]

#: Tolerance on row sums of stochastic tensors (P, π, d: ``|Σ_j p_ij - 1| ≤ 1e-6``). float32
#: inputs are accepted, whose row sums carry errors of ~|S|·6e-8, hence not 1e-12; float64 tables
#: made by the package's generators and policies sum to 1 within ~1e-15.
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


def check_positive_or_none(name: str, value: float | None) -> float | None:
    """``None``, or a finite number > 0 (e.g. an optional bound such as ``max_gain``)."""
    return None if value is None else check_positive(name, value)


def check_choice(name: str, value: object, choices: Iterable) -> None:
    """Refuse a ``value`` that is not one of ``choices``."""
    if value not in choices:
        raise ValueError(f"{name}: must be one of {list(choices)}, got {value!r}")


def check_list(
    name: str,
    values: object,
    *,
    among: Iterable | None = None,
    distinct: bool = False,
    item: Callable[[str, Any], object] | None = None,
) -> None:
    """Refuse anything but a non-empty list (``distinct``: without repeats) whose entries are
    ``among`` the allowed values and pass ``item(f"{name}[i]", value)`` (e.g. ``check_positive``).

    Examples:
        >>> check_list("lrs", [0.1, 1.0], distinct=True, item=check_positive)
        >>> check_list("algos", ["ntd", "pg"], among=("ntd", "nac"))
        Traceback (most recent call last):
        ...
        ValueError: algos[1]: must be one of ['ntd', 'nac'], got 'pg'
    """
    if isinstance(values, str) or not isinstance(values, Sequence) or not values:
        raise ValueError(f"{name}: must be a non-empty list, got {values!r}")
    if distinct and len(set(values)) != len(values):
        raise ValueError(f"{name}: must be a list without repeats, got {values!r}")
    allowed = None if among is None else list(among)
    for i, v in enumerate(values):
        if allowed is not None:
            check_choice(f"{name}[{i}]", v, allowed)
        if item is not None:
            item(f"{name}[{i}]", v)


def check_ints(obj: object, low: int, *names: str) -> None:
    """:func:`check_int` of each attribute ``names`` of ``obj`` (a config) with bound ``low``."""
    for name in names:
        check_int(name, getattr(obj, name), low)


def check_path(name: str, value: object, *, allow_none: bool = False) -> None:
    """Refuse anything but a non-empty path string (or ``None`` when ``allow_none``)."""
    if value is None and allow_none:
        return
    if not isinstance(value, str) or not value:
        what = "a non-empty path or null" if allow_none else "a non-empty path"
        raise ValueError(f"{name}: must be {what}, got {value!r}")


def _is_integral(value: object) -> bool:
    """Any integral number (``3``, ``3.0``, a numpy or 0-d torch integer), not a bool."""
    try:
        return not isinstance(value, bool) and bool(int(value) == value)
    except (TypeError, ValueError, OverflowError, RuntimeError):
        return False


def check_int(name: str, value: object, low: int, *, strict: bool = True) -> int:
    """Refuse anything but an integer ``>= low`` (bools are refused); return it as int.

    ``strict`` (config fields) accepts only ``int`` objects; otherwise (constructor arguments)
    any integral number, e.g. ``3.0`` or a numpy integer, is accepted.

    Examples:
        >>> check_int("n_states", 3.0, 2, strict=False)
        3
        >>> check_int("n_states", 1, 2)
        Traceback (most recent call last):
        ...
        ValueError: n_states: must be an integer >= 2, got 1
    """
    if strict:
        ok = isinstance(value, int) and not isinstance(value, bool) and value >= low
    else:
        ok = _is_integral(value) and int(value) >= low
    if not ok:
        raise ValueError(f"{name}: must be an integer >= {low}, got {value!r}")
    return int(value)


def check_float_dtype(name: str, dtype: object) -> torch.dtype:
    """Refuse anything but a floating-point ``torch.dtype`` (e.g. a module's ``dtype``
    argument); return it.

    Examples:
        >>> check_float_dtype("dtype", torch.float32)
        torch.float32
        >>> check_float_dtype("dtype", torch.int64)
        Traceback (most recent call last):
        ...
        ValueError: dtype: expected a floating point torch.dtype, got torch.int64
    """
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"{name}: expected a floating point torch.dtype, got {dtype!r}")
    return dtype


def _as_tensor(name: str, value: object, dtype: torch.dtype, expected: str) -> torch.Tensor:
    """``torch.as_tensor(value, dtype)``, refused naming ``name`` (``expected``: what it should
    be) when ``value`` cannot be converted."""
    try:
        return torch.as_tensor(value, dtype=dtype)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"{name}: expected {expected}, got {value!r}") from None


def initial_tensor(
    name: str, value: object, shape: Sequence[int], dtype: torch.dtype, *, match_last: bool = False
) -> torch.Tensor:
    """An initial parameter (``theta0``, ``v0``, …): ``value`` as a finite ``dtype`` tensor of
    ``shape``, broadcast and copied. Refused naming ``name`` when it is not a tensor (or
    convertible), does not broadcast, or has a NaN or infinite entry; with ``match_last`` its
    last dim must already be ``shape[-1]`` (no broadcasting of the parameter dim).

    Examples:
        >>> initial_tensor("theta0", [1.0, -2.0], (3, 2), torch.float64).shape
        torch.Size([3, 2])
        >>> initial_tensor("theta0", [1.0], (3, 2), torch.float64, match_last=True)
        Traceback (most recent call last):
        ...
        ValueError: theta0: last dim must be 2, got (1,)
    """
    shape = tuple(shape)
    t = _as_tensor(name, value, dtype, f"a tensor broadcasting to {shape}")
    if match_last and (t.ndim == 0 or t.shape[-1] != shape[-1]):
        raise ValueError(f"{name}: last dim must be {shape[-1]}, got {tuple(t.shape)}")
    try:
        out = t.expand(shape).clone()
    except RuntimeError:
        raise ValueError(f"{name}: shape {tuple(t.shape)} does not broadcast to {shape}") from None
    if not torch.isfinite(out).all():
        raise ValueError(f"{name}: contains NaN or infinite entries")
    return out


def check_shape(name: str, shape: object, *, allow_int: bool = False) -> torch.Size:
    """Refuse anything but a sequence of integral sizes ``>= 1`` (a population, chain or batch
    shape; with ``allow_int`` one integer n, read as ``(n,)``); return it as a ``torch.Size``.

    Examples:
        >>> check_shape("population_shape", (2, 3.0))
        torch.Size([2, 3])
        >>> check_shape("batch_size", 4, allow_int=True)
        torch.Size([4])
        >>> check_shape("population_shape", (2, 0))
        Traceback (most recent call last):
        ...
        ValueError: population_shape: sizes must be positive, got (2, 0)
    """
    if allow_int and _is_integral(shape) and not torch.is_tensor(shape):
        shape = (shape,)
    try:
        sizes = tuple(shape)  # type: ignore[arg-type]
    except TypeError:
        sizes = None
    if sizes is None or not all(_is_integral(p) for p in sizes):
        raise ValueError(f"{name}: expected a sequence of positive ints, got {shape!r}")
    size = torch.Size([int(p) for p in sizes])
    if any(p < 1 for p in size):
        raise ValueError(f"{name}: sizes must be positive, got {tuple(size)}")
    return size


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
    t = _as_tensor(name, value, dtype, "a number or one number per learner")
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


def _all_finite(t: torch.Tensor) -> bool:
    """Whether every entry of a floating tensor is finite: its min and max are (both propagate
    NaN), two reductions without the bool temporary of ``isfinite(t).all()`` (~10x faster on the
    ``[900, 40, 2, 40]`` tables of bench/bench_validation.py); one host sync."""
    if t.numel() == 0:
        return True
    return bool(torch.isfinite(torch.stack([t.amin(), t.amax()])).all())


def _check_finite(name: str, t: torch.Tensor) -> None:
    if not torch.is_tensor(t):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if not torch.is_floating_point(t):
        raise ValueError(f"{name}: expected a floating point tensor, got dtype {t.dtype}")
    if not _all_finite(t):
        raise ValueError(f"{name}: contains NaN or infinite entries")


def _shape_str(t: object) -> str:
    return str(tuple(t.shape)) if torch.is_tensor(t) else type(t).__name__


def check_finite_tensor(
    name: str, t: torch.Tensor, trailing: Sequence[int | None] = (), *, what: str = ""
) -> torch.Tensor:
    """Refuse anything but a finite floating-point tensor with at least ``len(trailing)`` dims
    whose trailing dims equal ``trailing`` (``None``: any size). ``what`` names the expected shape
    in the message, e.g. ``"[..., S, A, n]"``. Returns ``t``."""
    if not torch.is_tensor(t) or t.ndim < len(trailing):
        want = f"a tensor {what}" if what else f"a tensor with >= {len(trailing)} dims"
        raise ValueError(f"{name}: expected {want}, got {_shape_str(t)}")
    if trailing:
        tail = t.shape[t.ndim - len(trailing) :]
        if any(e is not None and e != g for e, g in zip(trailing, tail, strict=True)):
            want = ", ".join("?" if e is None else str(e) for e in trailing)
            raise ValueError(
                f"{name}: expected {what or 'shape'} with trailing dims ({want}), got "
                f"{tuple(t.shape)}"
            )
    _check_finite(name, t)
    return t


def check_slice(
    td: object, population_shape: Sequence[int] | None = None, dims: str = "*population"
) -> torch.Size:
    """A collected slice, refused naming ``tensordict`` unless it is a TensorDict with a time
    dim last: batch dims ``[*population, *rest, T]`` (at least the time dim), or, given
    ``population_shape``, exactly ``[*population_shape, T]`` (``dims`` names the leading dims
    in the message). Returns its batch size.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> check_slice(TensorDict({}, batch_size=[3, 5]), (3,))
        torch.Size([3, 5])
        >>> check_slice(TensorDict({}, batch_size=[5]), (3,))
        Traceback (most recent call last):
        ...
        ValueError: tensordict: batch size must be [*population, T] = [3, T], got [5]
    """
    check_tensordict(td)
    bs = td.batch_size  # type: ignore[attr-defined]
    if population_shape is None:
        if len(bs) < 1:
            raise ValueError(
                "tensordict: expected batch dims [*population, *rest, T] with a time dim last, "
                f"got batch size {tuple(bs)}"
            )
    elif len(bs) != len(population_shape) + 1 or bs[:-1] != tuple(population_shape):
        want = ", ".join([*map(str, population_shape), "T"])
        raise ValueError(f"tensordict: batch size must be [{dims}, T] = [{want}], got {list(bs)}")
    return bs


def check_tensordict(td: object) -> None:
    """Refuse anything but a TensorDict (naming ``tensordict``)."""
    if not isinstance(td, TensorDictBase):
        raise ValueError(f"tensordict: expected a TensorDict, got {type(td).__name__}")


def tensordict_entry(td, key, name: str | None = None, *, finite: bool = False) -> torch.Tensor:
    """The entry ``key`` of the TensorDict ``td`` (a slice a loss or critic reads).

    Refused with a ValueError naming ``name`` (default: the key itself) when it is missing (the
    message lists the entries there are), and with ``finite=True`` when it is a floating-point
    tensor with a NaN or infinite entry (integer entries, e.g. the state indices a feature map
    looks up, are finite by construction).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": torch.ones(2)}, batch_size=[2])
        >>> tensordict_entry(td, "observation", finite=True).tolist()
        [1.0, 1.0]
        >>> tensordict_entry(td, ("next", "reward"))
        Traceback (most recent call last):
        ...
        ValueError: ('next', 'reward'): key not found in the tensordict (entries: ['observation'])
    """
    x = td.get(key, None)
    if x is None:
        where = f"{key}: key" if name is None else f"{name}: key {key!r}"
        entries = sorted(map(str, td.keys(True)))
        raise ValueError(f"{where} not found in the tensordict (entries: {entries})")
    if finite and torch.is_tensor(x) and x.is_floating_point():
        check_finite_tensor(str(key) if name is None else name, x)
    return x


def check_probabilities(name: str, p: torch.Tensor, *, atol: float = STOCHASTIC_ATOL) -> None:
    """Refuse a tensor whose last dim is not a probability vector (finite, >= 0, rows summing to 1
    within ``atol``). Two reductions and a single host sync."""
    if not torch.is_tensor(p):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(p).__name__}")
    if not torch.is_floating_point(p):
        raise ValueError(f"{name}: expected a floating point tensor, got dtype {p.dtype}")
    if p.numel() == 0:
        return
    # a NaN or ±inf entry makes its row sum non-finite (and min propagates NaN): no third pass
    low, err = torch.stack([p.amin(), (p.sum(-1) - 1).abs().amax()]).tolist()
    if not (math.isfinite(low) and math.isfinite(err)):
        raise ValueError(f"{name}: contains NaN or infinite entries")
    if low < 0:
        raise ValueError(f"{name}: has negative entries (min {low:.3g})")
    if err > atol:
        raise ValueError(
            f"{name}: rows must sum to 1 over the last dim within {atol:g} "
            f"(max deviation {err:.3g})"
        )


def check_distribution_tensor(name: str, d: torch.Tensor, n_states: int) -> None:
    """Refuse an initial-state distribution of the wrong size or that is not a distribution."""
    _check_finite(name, d)
    if d.ndim < 1 or d.shape[-1] != n_states:
        raise ValueError(
            f"{name}: last dim must be the number of states {n_states}, got {tuple(d.shape)}"
        )
    check_probabilities(name, d)


def check_transition_tensor(
    name: str, P: torch.Tensor, *, ergodic: bool = True, min_states: int = 2
) -> None:
    """Check ``P[..., S, A, S]``: finite, non-negative, rows summing to one (within
    :data:`STOCHASTIC_ATOL`), at least ``min_states`` states, optionally ergodic.

    Ergodicity of the MDP is Assumption 1 of the thesis: the chain is irreducible and aperiodic for
    every policy.  For any policy with full support the support of ``P_pi`` is that of
    ``sum_a P[:, a, :]``, so it suffices to check the chain of the uniform policy (see
    :func:`torchrl_nsg._markov_base.is_ergodic`).
    """
    if not torch.is_tensor(P) or P.ndim < 3:
        raise ValueError(f"{name}: expected a tensor [..., S, A, S], got {_shape_str(P)}")
    if P.shape[-1] != P.shape[-3]:
        raise ValueError(
            f"{name}: expected [..., S, A, S] (first and last of the trailing dims equal), "
            f"got {tuple(P.shape)}"
        )
    if P.shape[-1] < min_states:
        raise ValueError(f"{name}: needs at least {min_states} states, got {P.shape[-1]}")
    if P.shape[-2] < 1:
        raise ValueError(f"{name}: needs at least one action, got shape {tuple(P.shape)}")
    check_probabilities(name, P)
    if ergodic:
        ok = is_ergodic(P.mean(-2))
        if not bool(ok.all()):
            bad = (~ok).nonzero()[:5].tolist()
            raise ValueError(
                f"{name}: the MDP is not ergodic (irreducible and aperiodic under a full-support "
                f"policy); first failing batch indices: {bad}"
            )


def check_stochastic_matrix(name: str, P: torch.Tensor) -> None:
    """Check a chain ``P[..., S, S]``: square, finite, non-negative, rows summing to one (within
    :data:`STOCHASTIC_ATOL`)."""
    if not torch.is_tensor(P) or P.ndim < 2 or P.shape[-1] != P.shape[-2] or P.shape[-1] < 1:
        raise ValueError(f"{name}: expected a square tensor [..., S, S], got {_shape_str(P)}")
    check_probabilities(name, P)


def check_nonnegative_matrix(name: str, P: torch.Tensor) -> None:
    """Check ``P[..., S, S]`` (a support: any non-negative matrix): square, finite, ``>= 0``."""
    if not torch.is_tensor(P) or P.ndim < 2 or P.shape[-1] != P.shape[-2]:
        raise ValueError(f"{name}: expected a square tensor [..., S, S], got {_shape_str(P)}")
    _check_finite(name, P)
    if P.numel() and bool((P < 0).any()):
        raise ValueError(f"{name}: has negative entries (min {P.min().item():.3g})")


def check_policy_tensor(name: str, pi: torch.Tensor, n_states: int, n_actions: int) -> None:
    """Check a policy table ``pi[..., S, A]``: the trailing dims, and rows on the probability
    simplex (finite, >= 0, summing to one within :data:`STOCHASTIC_ATOL`)."""
    if not torch.is_tensor(pi) or pi.ndim < 2 or pi.shape[-2:] != (n_states, n_actions):
        raise ValueError(
            f"{name}: expected [..., S={n_states}, A={n_actions}], got {_shape_str(pi)}"
        )
    check_probabilities(name, pi)


def check_batch_broadcast(**batches: torch.Size) -> torch.Size:
    """The broadcast of the batch shapes given by field name (in order); ValueError naming the
    first field whose batch shape does not broadcast with those before it."""
    shape = torch.Size()
    seen: list[str] = []
    for name, b in batches.items():
        try:
            shape = torch.broadcast_shapes(shape, b)
        except RuntimeError:
            raise ValueError(
                f"{name}: batch dims {tuple(b)} do not broadcast with {tuple(shape)} "
                f"(the batch dims of {', '.join(seen)})"
            ) from None
        seen.append(name)
    return shape


def check_action_tensor(name: str, a: torch.Tensor, n_actions: int) -> torch.Tensor:
    """Action indices ``a`` (any shape) as int64 after checking that every entry is an integer in
    ``[0, n_actions)``: integer dtypes, or floating dtypes holding integral values (``1.0`` is
    accepted, ``1.7`` and NaN are refused rather than truncated). One host sync."""
    if not torch.is_tensor(a):
        raise ValueError(f"{name}: expected a tensor of action indices, got {type(a).__name__}")
    if a.dtype == torch.bool or a.is_complex():
        raise ValueError(f"{name}: expected integer action indices, got dtype {a.dtype}")
    if a.numel() == 0:
        return a.long()
    if a.is_floating_point():
        lo, hi, frac = torch.stack(
            [a.amin(), a.amax(), (a - a.round()).abs().nan_to_num(1.0, 1.0, 1.0).amax()]
        ).tolist()
        if frac != 0 or not (math.isfinite(lo) and math.isfinite(hi)):
            bad = a[(a != a.round()) | ~torch.isfinite(a)].flatten()[0].item()
            raise ValueError(
                f"{name}: expected integer action indices, got the non-integer value {bad!r} "
                f"(dtype {a.dtype}; floats are not truncated)"
            )
    else:
        lo, hi = (int(x) for x in torch.aminmax(a))
    if lo < 0 or hi >= n_actions:
        raise ValueError(
            f"{name}: entries must lie in [0, {n_actions}), got min {lo:g}, max {hi:g}"
        )
    return a if a.dtype == torch.long else a.long()


def check_action_index(name: str, action: object, n_actions: int) -> int:
    """One action index as int: a Python or numpy integer, or a 0-dim numpy array / tensor of an
    integer dtype; an integral float (``1.0``) is accepted, a fractional one (``0.9``), NaN,
    bools, strings and arrays with dims (``[1]``, ``[0, 1]``) are refused."""
    if torch.is_tensor(action) or isinstance(action, np.ndarray):
        if action.ndim != 0:
            raise ValueError(
                f"{name}: expected one integer action in [0, {n_actions}), got an array of shape "
                f"{tuple(action.shape)}"
            )
        action = action.item()
    if isinstance(action, bool | np.bool_ | complex | np.complexfloating) or not isinstance(
        action, int | float | np.number
    ):
        raise ValueError(
            f"{name}: expected one integer action in [0, {n_actions}), got {action!r} "
            f"({type(action).__name__})"
        )
    if isinstance(action, float | np.floating) and not float(action).is_integer():
        raise ValueError(
            f"{name}: expected an integer action in [0, {n_actions}), got the non-integer "
            f"{action!r} (floats are not truncated)"
        )
    a = int(action)
    if not 0 <= a < n_actions:
        raise ValueError(f"{name}: must lie in [0, {n_actions}), got {action!r}")
    return a


F = TypeVar("F", bound=Callable)

#: True while the body of a :func:`checked` function runs: calls it makes to other checked
#: functions (e.g. ``analyze`` -> ``stationary_distribution``) then skip their checks.
_INSIDE_CHECKED = contextvars.ContextVar("torchrl_nsg_inside_checked", default=False)


def checked(checker: Callable[..., None]) -> Callable[[F], F]:
    """Decorator of a public entry point: before the body runs, ``checker`` is called with the
    call's arguments by name (defaults applied; it accepts ``**_`` for those it ignores) and raises
    a ValueError naming the bad one.

    The check runs once per public call: calls made from inside a checked function's body to
    other checked functions are not checked again (their inputs are derived from checked ones).
    The decorated function takes one more keyword, ``validate`` (default ``True``);
    ``validate=False`` skips the check (and those of the nested calls), for hot loops whose
    inputs were checked once (e.g. the chapter-5 learners of ``objectives/exact_metric.py``).
    The overhead of the skipped path is a context-variable read and write. The checker itself
    is the entry point's ``checker`` attribute (e.g. to time the checks alone).

    Examples:
        >>> from torchrl_nsg.exact import average_reward
        >>> average_reward.checker.__name__
        'check_average_reward_args'
    """

    def wrap(fn: F) -> F:
        sig = inspect.signature(fn)
        if "validate" in sig.parameters:
            raise TypeError(f"{fn.__qualname__}: 'validate' is added by @checked")

        @functools.wraps(fn)
        def entry(*args, validate: bool = True, **kwargs):
            if _INSIDE_CHECKED.get():
                return fn(*args, **kwargs)
            if validate:
                bound = sig.bind(*args, **kwargs)
                bound.apply_defaults()
                with torch.no_grad():
                    checker(**bound.arguments)
            token = _INSIDE_CHECKED.set(True)
            try:
                return fn(*args, **kwargs)
            finally:
                _INSIDE_CHECKED.reset(token)

        params = list(sig.parameters.values())
        extra = inspect.Parameter(
            "validate", inspect.Parameter.KEYWORD_ONLY, default=True, annotation="bool"
        )
        cut = next(
            (i for i, p in enumerate(params) if p.kind is inspect.Parameter.VAR_KEYWORD),
            len(params),
        )
        entry.__signature__ = sig.replace(parameters=[*params[:cut], extra, *params[cut:]])
        doc = (checker.__doc__ or "").strip()
        if fn.__doc__ and doc:
            lines = fn.__doc__.rstrip().splitlines()
            indent = next(
                (ln[: len(ln) - len(ln.lstrip())] for ln in reversed(lines[1:]) if ln.strip()),
                "",
            )
            body = "\n".join(indent + ln.strip() if ln.strip() else "" for ln in doc.splitlines())
            entry.__doc__ = (
                fn.__doc__.rstrip()
                + f"\n\n{indent}``validate`` (keyword, default True): check the inputs first "
                f"(ValueError naming the field):\n{body}\n"
            )
        entry.checker = checker  # type: ignore[attr-defined]
        return entry  # type: ignore[return-value]

    return wrap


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


#: default of a deprecated keyword: "not given" (distinct from every real value, None included).
UNSET = object()


def renamed(owner: str, old: str, new: str, old_value: object, new_value: object, default: object):
    """Resolve a keyword argument renamed from ``old`` to ``new`` (the old name kept as a
    deprecated alias for one release): returns the value to use. Giving the old name warns
    (``DeprecationWarning`` naming both); giving both is refused, naming ``new``."""
    if old_value is UNSET:
        return new_value
    try:
        same = new_value is default or bool(new_value == default)
    except (RuntimeError, TypeError, ValueError):  # e.g. a per-learner tensor
        same = False
    if not same:
        raise ValueError(
            f"{new}: given together with its deprecated alias {old!r}; give only {new!r}"
        )
    warnings.warn(
        f"{owner}: {old!r} is deprecated, use {new!r} (the old name goes in the next release)",
        DeprecationWarning,
        stacklevel=3,
    )
    return old_value
