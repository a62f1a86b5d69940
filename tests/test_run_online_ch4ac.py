"""run_online == Collector + LossModule + SGD for Kimura's AC, GPOMDP and Konda's AC.

The harness of tests/test_run_online.py (3 learners, each its own ``random_mdp(5)``, 1000 steps
of T = 1 slices, the policy's draws from torch's global RNG in both faces): both faces call the
same ``step`` of the loss, so θ and every buffer of the loss agree to rounding (1e-10; the only
difference allowed is the order of the operations in SGD's θ − lr·(−g) against θ + lr·g, which
is exact in IEEE arithmetic, so in practice they agree bit for bit).

Also: a non-finite reward in one learner's data is contained to that learner on the per-step
path (it stops at its last finite θ and is flagged ``diverged``; the others are bit for bit the
run without the fault).
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from test_run_online import LR, N, _setup, assert_faces_agree

from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.objectives import GPOMDPLoss, KimuraACLoss, KondaActorCriticLoss
from torchrl_nsg.training import run_online

STEPS = 1000

#: loss factories ``policy -> loss``: each loss with its main options (Kimura's λ one number
#: and one per learner, GPOMDP without and with the LSTD(0) value baseline, Konda with
#: forgetting and a λ > 0 trace); one Collector run costs ~10 s, so the list is kept short.
LOSSES: dict[str, Callable[[SigmoidPolicy], torch.nn.Module]] = {
    "kimura": lambda p: KimuraACLoss(p, gamma=0.9, lam=0.5, lam_v=0.3, alpha_v=0.05),
    "kimura_per_learner_lam": lambda p: KimuraACLoss(p, gamma=0.9, lam=[0.0, 0.5, 0.9]),
    "gpomdp_plain": lambda p: GPOMDPLoss(p, gamma=0.9, baseline=None, mean_forgetting=0.99),
    "gpomdp_value": lambda p: GPOMDPLoss(p, gamma=0.9, baseline="value"),
    "konda_forgetting": lambda p: KondaActorCriticLoss(p, gamma=0.9, lam_w=0.5, beta=0.99),
}


@pytest.mark.parametrize("name", list(LOSSES))
def test_runner_equals_collector_loss_sgd(name: str) -> None:
    assert_faces_agree(LOSSES[name], STEPS)


class _FaultyEnv:
    """The env's tensor face with the reward of learner ``learner`` (all its chains) replaced
    by NaN at step ``at``."""

    def __init__(self, env, learner: int, at: int) -> None:
        self.env, self.learner, self.at, self.t = env, learner, at, 0

    def reset_tensors(self, mask=None):
        return self.env.reset_tensors(mask)

    def step_tensors(self, action):
        nobs, r, done, term = self.env.step_tensors(action)
        if self.t == self.at:
            r = r.clone()
            r[self.learner] = float("nan")
        self.t += 1
        return nobs, r, done, term


@pytest.mark.parametrize("name", ["kimura", "gpomdp_plain", "gpomdp_value", "konda_forgetting"])
def test_non_finite_data_is_contained(name: str) -> None:
    """A NaN reward of learner 1 at step 10 of 60: that learner's direction is not finite from
    then on (its critic, statistics or running mean carry the NaN), so it keeps the θ it had
    before step 10's update and is flagged; learners 0 and 2 equal the clean run bit for bit
    (every recursion is per learner, and each learner's draws do not depend on the others)."""
    at, steps = 10, 60
    _, env, policy, loss = _setup(LOSSES[name])
    _, env2, policy2, loss2 = _setup(LOSSES[name])
    torch.manual_seed(7)
    rec = {"theta": lambda: policy.theta}
    out = run_online(_FaultyEnv(env, 1, at), loss, steps=steps, lr=LR, record=rec)
    torch.manual_seed(7)
    clean = run_online(env2, loss2, steps=steps, lr=LR)
    assert out["diverged"].tolist() == [False, True, False]
    assert not clean["diverged"].any()
    assert not torch.isfinite(loss.direction()[1]).all()
    assert torch.isfinite(loss.direction()[[0, 2]]).all()
    torch.testing.assert_close(policy.theta[1], out["theta"][at][1], rtol=0, atol=0)
    assert (out["theta"][at][1] - out["theta"][0][1]).abs().max() > 0  # it had moved before
    torch.testing.assert_close(policy.theta[[0, 2]], policy2.theta[[0, 2]], rtol=0, atol=0)
    for key, ref in loss2.state_dict().items():
        new = loss.state_dict()[key]
        if new.ndim and new.shape[0] == N:
            torch.testing.assert_close(new[[0, 2]], ref[[0, 2]], rtol=0, atol=0, msg=key)
