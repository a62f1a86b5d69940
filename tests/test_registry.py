"""The algorithm registry: every name builds its loss, the schemas hold the constructors'
defaults, unknown names and keywords are refused naming them."""

from __future__ import annotations

import dataclasses
import inspect

import pytest
import torch

from torchrl_nsg.envs import three_state
from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.objectives import LOSSES, build_loss, loss_class, loss_schema


def _networks(name: str, policy: SigmoidPolicy) -> tuple:
    if name == "exact_metric":
        m = three_state()
        return (policy, m.P, m.R, m.features)
    return (policy,)


@pytest.mark.parametrize("name", sorted(LOSSES))
def test_every_name_builds_its_loss_with_its_schema_defaults(name):
    """``build_loss(name, ..., **asdict(loss_schema(name)()))`` is the loss built with its
    defaults: the same class and the same state (keys and values)."""
    policy = SigmoidPolicy(2, population_shape=(3,))
    nets = _networks(name, policy)
    defaults = dataclasses.asdict(loss_schema(name)())
    by_schema = build_loss(name, *nets, **defaults)
    plain = loss_class(name)(*nets)
    assert type(by_schema) is LOSSES[name]
    a, b = by_schema.state_dict(), plain.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


@pytest.mark.parametrize("name", sorted(LOSSES))
def test_schema_fields_are_the_constructors_scalar_keywords(name):
    """Each field is a constructor argument with the constructor's default; networks and
    tensors are not fields."""
    params = inspect.signature(LOSSES[name].__init__).parameters
    for f in dataclasses.fields(loss_schema(name)):
        if f.name in params:
            assert params[f.name].default == f.default, f.name
    names = {f.name for f in dataclasses.fields(loss_schema(name))}
    assert not names & {"actor_network", "value_critic", "lsd_critic", "P", "R", "features"}


def test_extended_ntd_schema_includes_the_ntd_arguments_it_passes_on():
    names = {f.name for f in dataclasses.fields(loss_schema("extended_ntd"))}
    assert {"alpha_b", "lam_b", "b2", "gamma", "lam_w", "alpha_w", "max_gain"} <= names


def test_unknown_name_and_keyword_are_refused():
    with pytest.raises(ValueError, match=r"^algorithm: must be one of .*'nope'"):
        build_loss("nope", SigmoidPolicy(2))
    with pytest.raises(ValueError, match=r"^nsg\.gama: not an argument of NSGLoss"):
        build_loss("nsg", SigmoidPolicy(2), gama=0.9)
