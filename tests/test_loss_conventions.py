"""TorchRL's LossModule conventions, truthful for every loss of the package
(torchrl_nsg/objectives/common.py, ``LossConventions``).

On a real Collector slice (``FiniteMDPEnv``, 2 learners × 10 steps) each loss's ``in_keys`` is
exactly the set of keys its ``forward`` reads from the slice (recorded by wrapping the
tensordict's ``get``/``__getitem__``), ``out_keys`` exactly the keys of the TensorDict it returns
(with and without an exact reference, whose keys it adds), and it writes nothing into the
slice but the LSD losses' ψ (their critic's ``score_key``). ``set_keys`` moves ``in_keys``,
``select_out_keys`` works, ``functional`` is False, and ``make_value_estimator`` refuses with
a message that names the loss's critic and how to configure it.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from tensordict import TensorDictBase
from tensordict.utils import unravel_key
from torchrl.collectors import Collector

from torchrl_nsg.envs import FiniteMDPEnv, random_mdp
from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.objectives import (
    ExactMetricLoss,
    ExtendedNTDLoss,
    GPOMDPLoss,
    KimuraACLoss,
    KondaActorCriticLoss,
    LSLSDPGLoss,
    NACLoss,
    NSGLoss,
    NTDLoss,
)

S, N, T = 4, 2, 10

#: ``policy -> loss`` for every streaming loss (and its variants whose outputs differ)
LOSSES: dict[str, Callable] = {
    "ntd": lambda p: NTDLoss(p, gamma=0.9, lam_w=0.5),
    "ntd_ls": lambda p: NTDLoss(p, gamma=0.9, estimator="least_squares"),
    "extended_ntd": lambda p: ExtendedNTDLoss(p, gamma=0.9, alpha_b=0.01),
    "nac": lambda p: NACLoss(p, gamma=0.9, update_every=5),
    "kimura_ac": lambda p: KimuraACLoss(p, gamma=0.9, lam=0.5),
    "gpomdp": lambda p: GPOMDPLoss(p, gamma=0.9, baseline="value"),
    "gpomdp_raw": lambda p: GPOMDPLoss(p, gamma=0.9, baseline=None),
    "konda_ac": lambda p: KondaActorCriticLoss(p, gamma=0.9),
    "lslsd_none": lambda p: LSLSDPGLoss(p, baseline="none"),
    "lslsd_b_star": lambda p: LSLSDPGLoss(p, baseline="b_star", beta=0.99),
    "nsg_ls": lambda p: NSGLoss(p),
    "nsg_ls_b": lambda p: NSGLoss(p, baseline="b"),
    "nsg_gradient": lambda p: NSGLoss(p, estimator="gradient"),
}
#: the losses with ``set_exact_reference``
WITH_REFERENCE = ("gpomdp", "konda_ac", "lslsd_b_star", "nsg_ls")
#: the critic each loss names in make_value_estimator's message (None: no critic module)
CRITIC = {
    "ntd": "value_critic",
    "ntd_ls": "value_critic",
    "extended_ntd": "value_critic",
    "nac": None,
    "kimura_ac": "value_critic",
    "gpomdp": "value_critic",
    "gpomdp_raw": None,
    "konda_ac": "value_critic",
    "lslsd_none": "lsd_critic",
    "lslsd_b_star": "lsd_critic",
    "nsg_ls": "lsd_critic",
    "nsg_ls_b": "lsd_critic",
    "nsg_gradient": "lsd_critic",
}


def _mdp():
    return random_mdp(S, batch_shape=(N,), generator=torch.Generator().manual_seed(0))


def _slice(policy) -> TensorDictBase:
    """One Collector slice ``[N, T]`` (the keys a user's loop hands a loss)."""
    env = FiniteMDPEnv.from_mdp(_mdp(), seed=1)
    torch.manual_seed(0)
    collector = Collector(
        env,
        policy,
        frames_per_batch=N * T,
        total_frames=N * T,
        auto_register_policy_transforms=False,
    )
    try:
        return next(iter(collector))
    finally:
        collector.shutdown()


class _Spy:
    """Records the keys read (``get``, ``[]``) and written (``set``, ``[]=``) on one tensordict
    (not on its sub-tensordicts: a nested key is recorded as the full key)."""

    def __init__(self, monkeypatch, td: TensorDictBase) -> None:
        self.reads: list = []
        self.writes: list = []
        cls = type(td)
        get, getitem, set_, setitem = cls.get, cls.__getitem__, cls.set, cls.__setitem__
        spy = self

        def _get(self, key, *args, **kwargs):
            if self is td:
                spy.reads.append(unravel_key(key))
            return get(self, key, *args, **kwargs)

        def _getitem(self, key):
            if self is td and isinstance(key, (str, tuple)):
                spy.reads.append(unravel_key(key))
            return getitem(self, key)

        def _set(self, key, *args, **kwargs):
            if self is td:
                spy.writes.append(unravel_key(key))
            return set_(self, key, *args, **kwargs)

        def _setitem(self, key, value):
            if self is td and isinstance(key, (str, tuple)):
                spy.writes.append(unravel_key(key))
            return setitem(self, key, value)

        monkeypatch.setattr(cls, "get", _get)
        monkeypatch.setattr(cls, "__getitem__", _getitem)
        monkeypatch.setattr(cls, "set", _set)
        monkeypatch.setattr(cls, "__setitem__", _setitem)


def _build(name: str, reference: bool = False):
    mdp = _mdp()
    policy = SigmoidPolicy(S, population_shape=(N,), theta0=mdp.theta0)
    loss = LOSSES[name](policy)
    if reference:
        loss.set_exact_reference(mdp.P, mdp.R, mdp.features)
    return policy, loss


@pytest.mark.parametrize(
    ("name", "reference"),
    [(n, False) for n in LOSSES] + [(n, True) for n in WITH_REFERENCE],
)
def test_keys_are_what_forward_reads_and_returns(name: str, reference: bool, monkeypatch) -> None:
    policy, loss = _build(name, reference)
    td = _slice(policy)
    declared_in, declared_out = list(loss.in_keys), list(loss.out_keys)
    spy = _Spy(monkeypatch, td)
    out = loss(td)
    monkeypatch.undo()
    assert len(declared_in) == len(set(declared_in))
    assert set(spy.reads) == set(declared_in)
    assert list(out.keys()) == declared_out
    if reference:
        assert {"exact_gradient", "exact_natural_gradient"} & set(declared_out)
    if name.startswith(("lslsd", "nsg")):  # ψ of the slice, for the critic's own face
        assert spy.writes == [loss.lsd_critic.score_key]
    else:
        assert spy.writes == []
    assert loss.functional is False


def test_exact_metric_loss_keys(monkeypatch) -> None:
    mdp = _mdp()
    policy = SigmoidPolicy(S, population_shape=(N,), theta0=mdp.theta0)
    loss = ExactMetricLoss(policy, mdp.P, mdp.R, mdp.features)
    td = _slice(policy)
    spy = _Spy(monkeypatch, td)
    out = loss(td)
    monkeypatch.undo()
    assert loss.in_keys == [] and spy.reads == [] and spy.writes == []
    assert list(out.keys()) == loss.out_keys
    assert loss.functional is False
    with pytest.raises(NotImplementedError, match=r"^make_value_estimator: ExactMetricLoss .*"):
        loss.make_value_estimator()


def test_set_keys_moves_in_keys() -> None:
    _, loss = _build("ntd")
    loss.set_keys(reward=("next", "r"), done=None)
    assert ("next", "r") in loss.in_keys and ("next", "reward") not in loss.in_keys
    assert ("next", "done") in loss.in_keys  # None restores the default
    _, nsg = _build("nsg_ls")
    nsg.set_keys(lsd_observation="x")
    assert nsg.in_keys == [
        "observation",
        ("next", "reward"),
        "action",
        "x",
        ("next", "observation"),
    ]


def test_select_out_keys() -> None:
    policy, loss = _build("lslsd_b_star")
    td = _slice(policy)
    loss.select_out_keys("loss_actor", "pg_estimate")
    assert loss.out_keys == ["loss_actor", "pg_estimate"]
    assert set(loss(td).keys()) == {"loss_actor", "pg_estimate"}
    loss.reset_out_keys()
    assert loss.out_keys == ["loss_actor", "diverged", "pg_estimate", "pg_norm", "baseline_param"]
    assert list(loss(td).keys()) == loss.out_keys


@pytest.mark.parametrize("name", list(LOSSES))
def test_make_value_estimator_names_the_critic(name: str) -> None:
    _, loss = _build(name)
    cls = type(loss).__name__
    with pytest.raises(NotImplementedError) as info:
        loss.make_value_estimator()
    msg = str(info.value)
    assert msg.startswith(f"make_value_estimator: {cls} uses no TorchRL value estimator")
    critic = CRITIC[name]
    if critic is None:
        assert "has no critic module" in msg
    else:  # the critic's attribute, its class and the constructor argument that sets it
        kind = type(getattr(loss, critic)).__name__
        assert f"its critic is {critic} = {kind}(" in msg
        assert f"pass {critic}= to {cls}(...)" in msg
    assert f"help({cls})" in msg
