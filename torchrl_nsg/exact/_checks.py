"""Input checks of the exact layer's public functions (one checker per entry point).

Each checker receives the entry point's arguments by name (see
:func:`torchrl_nsg._validation.checked`) and raises a ValueError whose message starts with the
offending argument: non-finite tensors,
``P`` rows that are negative or do not sum to one and ``pi`` rows off the simplex (both within
:data:`torchrl_nsg._validation.STOCHASTIC_ATOL` = 1e-6), trailing shapes that do not match the
shapes of the module docstrings (``P: expected [..., S, A, S], got ...``) and batch dims that do
not broadcast. The checks cost O(size of the inputs) and one host sync per tensor; the learners,
which check their tables once at construction, call the entry points with ``validate=False``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from torchrl_nsg._validation import (
    check_batch_broadcast,
    check_finite_tensor,
    check_in_range,
    check_int,
    check_nonnegative_matrix,
    check_policy_tensor,
    check_positive,
    check_probabilities,
    check_stochastic_matrix,
    check_transition_tensor,
)

SA = "[..., S, A, S]"


def _P(P: torch.Tensor) -> tuple[int, int]:
    check_transition_tensor("P", P, ergodic=False, min_states=1)
    return P.shape[-1], P.shape[-2]


def _R(R: torch.Tensor, S: int, A: int) -> None:
    check_finite_tensor("R", R, (S, A, S), what=f"[..., S={S}, A={A}, S={S}] like P")


def _pi(pi: torch.Tensor, S: int, A: int) -> None:
    check_policy_tensor("pi", pi, S, A)


def _score(score: torch.Tensor, S: int, A: int) -> None:
    check_finite_tensor("score", score, (S, A, None), what=f"[..., S={S}, A={A}, n]")


def _d(name: str, d: torch.Tensor | None, S: int) -> None:
    if d is None:
        return
    check_finite_tensor(name, d, (S,), what=f"[..., S={S}]")
    check_probabilities(name, d)


def check_policy_chain_args(P, pi, **_) -> None:
    """``P`` stochastic ``[..., S, A, S]``, ``pi`` on the simplex ``[..., S, A]``."""
    S, A = _P(P)
    _pi(pi, S, A)
    check_batch_broadcast(P=P.shape[:-3], pi=pi.shape[:-2])


def check_expected_reward_args(P, R, **_) -> None:
    """``P`` stochastic ``[..., S, A, S]``, ``R`` finite of the same trailing shape."""
    S, A = _P(P)
    _R(R, S, A)
    check_batch_broadcast(P=P.shape[:-3], R=R.shape[:-3])


def check_average_reward_args(P, R, pi, **_) -> None:
    """``P`` stochastic ``[..., S, A, S]``, ``R`` finite like ``P``, ``pi`` on the simplex
    ``[..., S, A]``, batch dims broadcastable."""
    S, A = _P(P)
    _R(R, S, A)
    _pi(pi, S, A)
    check_batch_broadcast(P=P.shape[:-3], R=R.shape[:-3], pi=pi.shape[:-2])


def check_differential_values_args(P, R, pi, d=None, **_) -> None:
    """As :func:`average_reward`, and ``d`` (if given) a distribution ``[..., S]``."""
    check_average_reward_args(P, R, pi)
    _d("d", d, P.shape[-1])


def check_lsd_args(P, pi, score, d=None, **_) -> None:
    """``P`` stochastic, ``pi`` on the simplex, ``score`` finite ``[..., S, A, n]``, ``d`` (if
    given) a distribution ``[..., S]``, batch dims broadcastable."""
    S, A = _P(P)
    _pi(pi, S, A)
    _score(score, S, A)
    _d("d", d, S)
    check_batch_broadcast(P=P.shape[:-3], pi=pi.shape[:-2], score=score.shape[:-3])


def check_analyze_args(P, R, pi, score, *, rcond, stationary=None, **_) -> None:
    """``P`` stochastic ``[..., S, A, S]``, ``R`` finite like ``P``, ``pi`` on the simplex
    ``[..., S, A]``, ``score`` finite ``[..., S, A, n]``, batch dims broadcastable, ``rcond``
    positive, ``stationary`` (if given) a distribution ``[..., S]``."""
    S, A = _P(P)
    _R(R, S, A)
    _pi(pi, S, A)
    _score(score, S, A)
    check_batch_broadcast(P=P.shape[:-3], R=R.shape[:-3], pi=pi.shape[:-2], score=score.shape[:-3])
    check_positive("rcond", rcond)
    _d("stationary", stationary, S)


def check_discounted_args(P, R, pi, score, gamma, **_) -> None:
    """As :func:`analyze`, and ``gamma`` in ``[0, 1)``."""
    check_analyze_args(P, R, pi, score, rcond=1.0)
    check_in_range("gamma", gamma, 0.0, 1.0, high_inclusive=False)


def check_hessian_args(P, R, policy: Callable, theta, **_) -> None:
    """``P`` stochastic, ``R`` finite like ``P``, ``theta`` finite ``[..., n]``, ``policy``
    callable and returning ``pi[..., S, A]`` on the simplex at ``theta`` (called once here)."""
    S, A = _P(P)
    _R(R, S, A)
    check_finite_tensor("theta", theta, (None,), what="[..., n]")
    if not callable(policy):
        raise ValueError(f"policy: expected a callable theta -> pi, got {type(policy).__name__}")
    pi = policy(theta.detach())
    if not torch.is_tensor(pi):
        raise ValueError(f"policy: must return a tensor pi [..., S, A], got {type(pi).__name__}")
    check_policy_tensor("policy", pi, S, A)
    check_batch_broadcast(P=P.shape[:-3], R=R.shape[:-3], policy=pi.shape[:-2])


def check_sigmoid_hessian_args(P, R, pi, d=None, **_) -> None:
    """As :func:`average_reward` with two actions, and ``d`` (if given) a distribution."""
    if torch.is_tensor(pi) and pi.ndim >= 1 and pi.shape[-1] != 2:
        raise ValueError(f"pi: expected two actions [..., S, 2], got {tuple(pi.shape)}")
    check_differential_values_args(P, R, pi, d)


def check_weighted_least_squares_args(weights, basis, target, rcond, **_) -> None:
    """``weights`` finite non-negative ``[..., m]``, ``basis`` finite ``[..., m, n]``, ``target``
    finite ``[..., m]``, batch dims broadcastable, ``rcond`` positive."""
    check_finite_tensor("basis", basis, (None, None), what="[..., m, n]")
    m = basis.shape[-2]
    check_finite_tensor("weights", weights, (m,), what=f"[..., m={m}]")
    if bool((weights < 0).any()):
        raise ValueError(f"weights: has negative entries (min {weights.min().item():.3g})")
    check_finite_tensor("target", target, (m,), what=f"[..., m={m}]")
    check_batch_broadcast(
        basis=basis.shape[:-2], weights=weights.shape[:-1], target=target.shape[:-1]
    )
    check_positive("rcond", rcond)


def check_solve_metric_args(G, g, rcond, **_) -> None:
    """``G`` finite square ``[..., n, n]``, ``g`` finite ``[..., n]``, ``rcond`` positive."""
    check_finite_tensor("G", G, (None, None), what="[..., n, n]")
    n = G.shape[-1]
    if G.shape[-2] != n:
        raise ValueError(f"G: expected a square [..., n, n], got {tuple(G.shape)}")
    check_finite_tensor("g", g, (n,), what=f"[..., n={n}]")
    check_batch_broadcast(G=G.shape[:-2], g=g.shape[:-1])
    check_positive("rcond", rcond)


def check_pseudo_newton_args(H, grad, rel_floor, **_) -> None:
    """``H`` finite square ``[..., n, n]``, ``grad`` finite ``[..., n]``, ``rel_floor`` > 0."""
    check_finite_tensor("H", H, (None, None), what="[..., n, n]")
    n = H.shape[-1]
    if H.shape[-2] != n:
        raise ValueError(f"H: expected a square [..., n, n], got {tuple(H.shape)}")
    check_finite_tensor("grad", grad, (n,), what=f"[..., n={n}]")
    check_batch_broadcast(H=H.shape[:-2], grad=grad.shape[:-1])
    check_positive("rel_floor", rel_floor)


# ----- markov.py -----------------------------------------------------------------------------


def check_support_args(P, **_) -> None:
    """``P`` a finite non-negative square ``[..., S, S]`` (only its support is used)."""
    check_nonnegative_matrix("P", P)


def check_stationary_args(P_pi, **_) -> None:
    """``P_pi`` a stochastic chain ``[..., S, S]`` (finite, >= 0, rows summing to one)."""
    check_stochastic_matrix("P_pi", P_pi)


def check_fundamental_solve_args(P, d, rhs, **_) -> None:
    """``P`` a stochastic chain ``[..., S, S]``, ``d`` a distribution ``[..., S]``, ``rhs``
    finite ``[..., S, k]``, batch dims broadcastable."""
    check_stochastic_matrix("P", P)
    S = P.shape[-1]
    _d("d", d, S)
    check_finite_tensor("rhs", rhs, (S, None), what=f"[..., S={S}, k]")
    check_batch_broadcast(P=P.shape[:-2], d=d.shape[:-1], rhs=rhs.shape[:-2])


def check_limiting_matrix_args(P, squarings, **_) -> None:
    """``P`` a stochastic chain ``[..., S, S]``, ``squarings`` an integer >= 1."""
    check_stochastic_matrix("P", P)
    check_int("squarings", squarings, 1, strict=False)


# ----- optimal.py ----------------------------------------------------------------------------


def check_deterministic_gains_args(P, R, actions, **_) -> None:
    """``P``, ``R`` as :func:`expected_reward`, ``actions`` integer ``[..., S]`` in ``[0, A)``."""
    check_expected_reward_args(P, R)
    S, A = P.shape[-1], P.shape[-2]
    if not torch.is_tensor(actions) or actions.ndim < 1 or actions.shape[-1] != S:
        shape = tuple(actions.shape) if torch.is_tensor(actions) else type(actions).__name__
        raise ValueError(f"actions: expected an integer tensor [..., S={S}], got {shape}")
    if actions.is_floating_point() or actions.dtype == torch.bool or actions.is_complex():
        raise ValueError(f"actions: expected an integer (long) tensor, got dtype {actions.dtype}")
    if actions.numel() and not bool(((actions >= 0) & (actions < A)).all()):
        raise ValueError(f"actions: entries must lie in [0, {A})")
    check_batch_broadcast(P=P.shape[:-3], R=R.shape[:-3], actions=actions.shape[:-1])


def check_optimal_gain_args(P, R, max_iter, tol, **_) -> None:
    """``P``, ``R`` as :func:`expected_reward`, ``max_iter`` >= 1, ``tol`` >= 0."""
    check_expected_reward_args(P, R)
    check_int("max_iter", max_iter, 1, strict=False)
    check_positive("tol", tol, allow_zero=True)


def check_reward_range_args(P, R, method, **_) -> None:
    """``P``, ``R`` as :func:`expected_reward`; ``method`` one of the names below."""
    check_expected_reward_args(P, R)
    if method not in ("auto", "enumerate", "policy_iteration"):
        raise ValueError(
            f"method: must be 'auto', 'enumerate' or 'policy_iteration', got {method!r}"
        )
