"""Argument checks of ``torchrl_nsg._validation``: every refusal is a ValueError whose message
starts with the field name."""

from __future__ import annotations

import math

import pytest
import torch
from exact_helpers import DTYPE

from torchrl_nsg._validation import (
    check_distribution_tensor,
    check_features,
    check_in_range,
    check_positive,
    check_probabilities,
    check_transition_tensor,
)
from torchrl_nsg.exact import has_unique_recurrent_class, is_ergodic, reachability


def _good_P(S: int = 3) -> torch.Tensor:
    P = torch.softmax(
        torch.randn(S, 2, S, generator=torch.Generator().manual_seed(0), dtype=DTYPE), -1
    )
    return P


def test_good_transition_tensor_passes():
    check_transition_tensor("P", _good_P())
    check_transition_tensor("P", _good_P().expand(4, 3, 2, 3))  # batched
    check_transition_tensor("P", _good_P().float())  # float32 rows sum to 1 within 1e-6


def test_negative_entries():
    P = _good_P()
    P[0, 0, 0] -= 0.5
    P[0, 0, 1] += 0.5
    with pytest.raises(ValueError, match=r"^P: has negative entries"):
        check_transition_tensor("P", P)


def test_rows_not_summing_to_one():
    P = _good_P()
    P[1, 1] *= 1.01
    with pytest.raises(ValueError, match=r"^P: rows must sum to 1"):
        check_transition_tensor("P", P)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite(bad):
    P = _good_P()
    P[2, 0, 1] = bad
    with pytest.raises(ValueError, match=r"^P: contains NaN or infinite"):
        check_transition_tensor("P", P)


def test_reducible_refused():
    # states {0, 1} and {2} do not communicate under any action
    P = torch.zeros(3, 2, 3, dtype=DTYPE)
    P[0, :, 1] = P[1, :, 0] = 0.5
    P[0, :, 0] = P[1, :, 1] = 0.5
    P[2, :, 2] = 1.0
    with pytest.raises(ValueError, match=r"^my_field: the MDP is not ergodic"):
        check_transition_tensor("my_field", P)
    check_transition_tensor("my_field", P, ergodic=False)  # the check can be turned off


def test_periodic_refused():
    # a 4-ring where every action moves by ±1: period 2
    S = 4
    P = torch.zeros(S, 2, S, dtype=DTYPE)
    s = torch.arange(S)
    P[s, 0, (s + 1) % S] = 1.0
    P[s, 1, (s - 1) % S] = 1.0
    with pytest.raises(ValueError, match=r"^P: the MDP is not ergodic"):
        check_transition_tensor("P", P)
    # one bad MDP in a batch is enough; the message lists it
    batch = torch.stack([_good_P(S), P])
    with pytest.raises(ValueError, match=r"^P: .*\[\[1\]\]"):
        check_transition_tensor("P", batch)


@pytest.mark.parametrize(
    "P",
    [torch.ones(3, 3) / 3, torch.ones(3, 2, 4) / 4, torch.ones(1, 2, 1), [[[1.0]]]],
    ids=["2d", "non-square", "one-state", "list"],
)
def test_bad_shapes(P):
    with pytest.raises(ValueError, match=r"^P:"):
        check_transition_tensor("P", P)


def test_integer_dtype_refused():
    with pytest.raises(ValueError, match=r"^P: expected a floating point"):
        check_transition_tensor("P", torch.ones(2, 1, 2, dtype=torch.long))


def test_markov_structure_helpers():
    # 0 -> 1 -> 2 -> 0 cycle (periodic, irreducible) and the same with a self-loop (primitive)
    cyc = torch.tensor([[0, 1, 0], [0, 0, 1], [1, 0, 0]], dtype=DTYPE)
    assert reachability(cyc).all()
    assert not is_ergodic(cyc)
    lazy = 0.5 * (cyc + torch.eye(3, dtype=DTYPE))
    assert is_ergodic(lazy)
    # transient state 0 feeding one class: unique recurrent class, not ergodic
    tr = torch.tensor([[0.5, 0.5, 0], [0, 0.5, 0.5], [0, 0.5, 0.5]], dtype=DTYPE)
    assert has_unique_recurrent_class(tr) and not is_ergodic(tr)
    two = torch.eye(2, dtype=DTYPE)
    assert not has_unique_recurrent_class(two)


def test_scalar_checks():
    assert check_in_range("x", 0.5, 0, 1) == 0.5
    for bad in (1.5, -0.1, float("nan"), "abc", None):
        with pytest.raises(ValueError, match=r"^x:"):
            check_in_range("x", bad, 0, 1)
    with pytest.raises(ValueError, match=r"^x: must lie in \(0, 1\]"):
        check_in_range("x", 0.0, 0, 1, low_inclusive=False)
    assert check_positive("lr", 1e-3) == 1e-3
    for bad in (0.0, -1.0, math.inf):
        with pytest.raises(ValueError, match=r"^lr:"):
            check_positive("lr", bad)
    assert check_positive("lam", 0.0, allow_zero=True) == 0.0


def test_probability_distribution_and_feature_checks():
    check_probabilities("p", torch.tensor([0.2, 0.8]))
    with pytest.raises(ValueError, match=r"^p:"):
        check_probabilities("p", torch.tensor([0.2, 0.7]))
    check_distribution_tensor("d0", torch.tensor([0.5, 0.5]), 2)
    with pytest.raises(ValueError, match=r"^d0: last dim"):
        check_distribution_tensor("d0", torch.tensor([0.5, 0.5]), 3)
    check_features("phi", torch.zeros(4, 3), 4, 3)
    with pytest.raises(ValueError, match=r"^phi: expected shape"):
        check_features("phi", torch.zeros(5, 3), 4)
    with pytest.raises(ValueError, match=r"^phi: expected 2 features"):
        check_features("phi", torch.zeros(4, 3), 4, 2)
    with pytest.raises(ValueError, match=r"^phi: contains NaN"):
        check_features("phi", torch.full((4, 3), float("nan")), 4)
