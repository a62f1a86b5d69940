"""Hyper-parameters given per learner: a sweep as one population equals separate runs."""

from __future__ import annotations

import pytest
import torch
from stream_helpers import small_slice

from torchrl_nsg.modules import SigmoidPolicy, TDLambdaValueCritic
from torchrl_nsg.objectives import KimuraACLoss, NTDLoss

GAMMA = 0.9


def _critic(policy):
    return TDLambdaValueCritic(
        policy.n_features,
        alpha_v=0.05,
        gamma=GAMMA,
        lam=0.5,
        population_shape=policy.population_shape,
    )


def _single(policy: SigmoidPolicy, i: int) -> SigmoidPolicy:
    return SigmoidPolicy(policy.n_features, population_shape=(1,), theta0=policy.theta[i : i + 1])


@pytest.mark.parametrize("estimator", ["gradient", "least_squares"])
def test_ntd_sweep_equals_separate_runs(estimator):
    """Learner i of a population with (β_i, λ_i, α_i) = a population of one with those values
    (3 learners × 5 chains × 25 steps; same data; tolerance: rounding)."""
    policy, _, td = small_slice(steps=25)
    betas, lams, alphas = [0.9, 0.99, 1.0], [0.0, 0.5, 0.9], [0.05, 0.1, 0.2]
    kw = dict(gamma=GAMMA, estimator=estimator, normalize_step=True, norm_forgetting=0.99)
    swept = NTDLoss(policy, _critic(policy), beta=betas, lam_w=lams, alpha_w=alphas, **kw)
    out = swept(td)
    for i in range(3):
        p1 = _single(policy, i)
        one = NTDLoss(p1, _critic(p1), beta=betas[i], lam_w=lams[i], alpha_w=alphas[i], **kw)
        o1 = one(td[i : i + 1])
        torch.testing.assert_close(out["npg_estimate"][i], o1["npg_estimate"][0])
        torch.testing.assert_close(out["step_size"][i], o1["step_size"][0])
        torch.testing.assert_close(swept.z_w[i], one.z_w[0])


def test_kimura_sweep_equals_separate_runs():
    policy, _, td = small_slice(steps=25)
    lams = torch.tensor([0.0, 0.5, 0.99], dtype=torch.float64)
    swept = KimuraACLoss(policy, _critic(policy), gamma=GAMMA, lam=lams)
    out = swept(td)
    for i in range(3):
        p1 = _single(policy, i)
        one = KimuraACLoss(p1, _critic(p1), gamma=GAMMA, lam=float(lams[i]))
        o1 = one(td[i : i + 1])
        torch.testing.assert_close(out["direction"][i], o1["direction"][0])


def test_per_learner_values_are_checked():
    policy, _, _ = small_slice(steps=2)
    with pytest.raises(ValueError, match=r"^beta\[1\]"):
        NTDLoss(policy, beta=[0.9, 1.5, 1.0])
    with pytest.raises(ValueError, match=r"^lam_w: shape"):
        NTDLoss(policy, lam_w=[0.1, 0.2])
    with pytest.raises(ValueError, match=r"^alpha_w\[0\]"):
        NTDLoss(policy, alpha_w=[0.0, 0.1, 0.1])
    with pytest.raises(ValueError, match=r"^lam\[2\]"):
        KimuraACLoss(policy, lam=[0.1, 0.2, -1.0])
