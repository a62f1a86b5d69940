"""train_online: records, checkpoint/resume with identical results, bad arguments."""

from __future__ import annotations

import pytest
import torch

from torchrl_nsg.envs.generators import random_mdp
from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.objectives import ExactMetricLoss
from torchrl_nsg.training import train_online


def _make():
    m = random_mdp(5, batch_shape=(6,), generator=torch.Generator().manual_seed(0))
    pol = SigmoidPolicy(5, population_shape=(6,), theta0=m.theta0)
    loss = ExactMetricLoss(pol, m.P, m.R, m.features, metric="kakade")
    return pol, loss, torch.optim.SGD(pol.parameters(), lr=0.1, momentum=0.5)


def test_records_and_monotone_ascent():
    _, loss, opt = _make()
    hist = train_online(loss, opt, steps=40, record_every=10)
    assert hist["step"].tolist() == [0, 10, 20, 30, 40]
    assert hist["average_reward"].shape == (5, 6)
    assert (hist["average_reward"][-1] > hist["average_reward"][0]).all()


def test_checkpoint_resume_is_identical(tmp_path):
    pol, loss, opt = _make()
    straight = train_online(loss, opt, steps=30)
    theta_straight = pol.theta.detach().clone()

    ckpt = tmp_path / "run.pt"
    pol, loss, opt = _make()
    train_online(loss, opt, steps=12, checkpoint_path=ckpt, checkpoint_every=4)
    # a fresh process: new objects, resumed from the checkpoint (momentum state included)
    pol, loss, opt = _make()
    resumed = train_online(loss, opt, steps=30, checkpoint_path=ckpt, checkpoint_every=4)
    # Identical up to rounding: BLAS/LAPACK reductions may order sums differently for tensors
    # restored from disk (memory alignment), which moves results by ~1e-15 relative per step.
    torch.testing.assert_close(pol.theta.detach(), theta_straight, rtol=1e-12, atol=0)
    torch.testing.assert_close(
        resumed["average_reward"], straight["average_reward"], rtol=1e-12, atol=0
    )
    assert resumed["step"].tolist() == straight["step"].tolist()


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"steps": -1}, "steps"),
        ({"steps": 3, "record_every": 0}, "record_every"),
        ({"steps": 3, "checkpoint_every": -2}, "checkpoint_every"),
    ],
)
def test_bad_arguments(kwargs, field):
    _, loss, opt = _make()
    with pytest.raises(ValueError, match=field):
        train_online(loss, opt, **kwargs)
