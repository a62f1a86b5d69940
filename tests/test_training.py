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


def test_run_online_stop_run_ends_the_run_where_a_shorter_run_ends():
    """``on_step`` raising StopRun after step t: the run is the run of t + 1 steps (same θ, same
    records, ``steps_run`` = t + 1), e.g. fig 3.4 stopping once every learner succeeded."""
    from torchrl_nsg.envs import FiniteMDPEnv, kakade_two_state
    from torchrl_nsg.modules import SigmoidPolicy
    from torchrl_nsg.objectives import NTDLoss
    from torchrl_nsg.training import StopRun, run_online

    def run(steps, on_step=None):
        mdp = kakade_two_state()
        env = FiniteMDPEnv.from_mdp(mdp, batch_size=(3,), seed=0)
        policy = SigmoidPolicy(2, population_shape=(3,), theta0=mdp.theta0)
        loss = NTDLoss(policy, gamma=0.9, beta=0.99, alpha_w=0.05)
        out = run_online(
            env,
            loss,
            steps=steps,
            lr=0.1,
            generator=torch.Generator().manual_seed(1),
            record={"theta": lambda: policy.theta},
            record_every=4,
            on_step=on_step,
        )
        return out, policy.theta.clone()

    def stop_at_9(t, _tr):
        if t == 9:
            raise StopRun

    stopped, theta_stopped = run(100, stop_at_9)
    short, theta_short = run(10)
    assert stopped["steps_run"] == short["steps_run"] == 10
    assert stopped["step"].tolist() == short["step"].tolist() == [0, 4, 8, 10]
    torch.testing.assert_close(stopped["theta"], short["theta"], rtol=0, atol=0)
    torch.testing.assert_close(theta_stopped, theta_short, rtol=0, atol=0)
    assert not theta_short.equal(kakade_two_state().theta0.expand(3, 2))  # θ moved
