"""Support (graph) structure of Markov chains: reachability, recurrent classes, ergodicity.

Pure torch, importing nothing from the package, so that the base :mod:`torchrl_nsg._validation`
can check thesis Assumption 1 (ergodic MDPs) without reaching up into the exact layer;
:mod:`torchrl_nsg.exact.markov` re-exports these functions with input checks. They look only at
the support ``P > 0`` of ``P[..., S, S]`` (any non-negative matrix), with arbitrary leading batch
dims ``[...]``, and do no input checks of their own.
"""

from __future__ import annotations

import math

import torch

__all__ = ["has_unique_recurrent_class", "is_ergodic", "reachability"]


def _bool_matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a.double() @ b.double()) > 0


def reachability(P: torch.Tensor) -> torch.Tensor:
    """Reflexive-transitive closure of the support of ``P[..., S, S]``: ``out[..., i, j]`` is True
    iff ``j`` can be reached from ``i`` in zero or more steps. Cost O(S³ log S)."""
    S = P.shape[-1]
    eye = torch.eye(S, dtype=torch.bool, device=P.device)
    reach = (P > 0) | eye
    for _ in range(max(1, math.ceil(math.log2(max(S, 2))))):
        reach = _bool_matmul(reach, reach)
    return reach


def has_unique_recurrent_class(P: torch.Tensor) -> torch.Tensor:
    """True where ``P[..., S, S]`` has exactly one recurrent class (transient states allowed).

    A finite chain has a single closed class iff some state is reachable from every state.
    """
    return reachability(P).all(-2).any(-1)


def is_ergodic(P: torch.Tensor) -> torch.Tensor:
    """True where ``P[..., S, S]`` is irreducible and aperiodic (primitive).

    A non-negative matrix is primitive iff its power ``(S-1)² + 1`` (Wielandt's bound) is positive;
    the support is squared until the exponent passes that bound (powers of a primitive matrix stay
    positive past it).
    """
    S = P.shape[-1]
    B = P > 0
    bound = (S - 1) ** 2 + 1
    k = 1
    while k < bound:
        B = _bool_matmul(B, B)
        k *= 2
    return B.all(-1).all(-1)
