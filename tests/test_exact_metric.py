"""ExactMetricLoss: the loss gradient is minus the exact direction, SGD(lr=α) is θ += αG⁺∇R,
populations equal single learners, logit bound and containment of numerical faults."""

from __future__ import annotations

import pytest
import torch

from torchrl_nsg.envs.generators import kakade_two_state, random_mdp
from torchrl_nsg.exact import analyze
from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.objectives import ExactMetricLoss
from torchrl_nsg.training import train_online


def _step(loss, opt):
    out = loss()
    opt.zero_grad()
    out["loss_actor"].backward()
    opt.step()
    loss.after_step()
    return out


@pytest.mark.parametrize(
    "metric,key", [("identity", "policy_gradient"), ("kakade", "kakade_npg"), ("nsg", "nsg")]
)
@pytest.mark.parametrize("coordinates", ["theta", "logit"])
def test_sgd_step_is_exact_direction(metric, key, coordinates):
    m = random_mdp(5, batch_shape=(4,), generator=torch.Generator().manual_seed(3))
    pol = SigmoidPolicy(5, population_shape=(4,), theta0=m.theta0)
    loss = ExactMetricLoss(pol, m.P, m.R, m.features, metric=metric, coordinates=coordinates)
    pi, sc = pol.table(m.features)
    ref = analyze(m.P, m.R, pi.detach(), sc.detach())[key]
    theta0 = pol.theta.detach().clone()
    opt = torch.optim.SGD(pol.parameters(), lr=0.01)
    _step(loss, opt)
    # θ-space and logit-space solves agree to ~1e-9 on these well-conditioned policies
    torch.testing.assert_close(pol.theta.detach(), theta0 + 0.01 * ref, rtol=1e-8, atol=1e-10)


def test_logit_coordinates_solve_accurately_near_saturation():
    """Near-saturated policies (|logits| up to 30): F·w = ∇R holds to 1e-8 relative in θ-space
    when solved in logit coordinates (docs/design.md#natural-gradient-solves-near-saturation)."""
    m = random_mdp(10, batch_shape=(20,), generator=torch.Generator().manual_seed(5))
    g = torch.Generator().manual_seed(6)
    logits = 30 * (2 * torch.rand(20, 10, generator=g, dtype=torch.float64) - 1)
    theta = torch.linalg.solve(m.features, logits.unsqueeze(-1)).squeeze(-1)
    for metric, fkey in [("kakade", "fisher_action"), ("nsg", "fisher_state_action")]:
        pol = SigmoidPolicy(10, population_shape=(20,), theta0=theta)
        loss = ExactMetricLoss(pol, m.P, m.R, m.features, metric=metric, coordinates="logit")
        _, grad, w = loss._analyze()
        pi, sc = pol.table(m.features)
        F = analyze(m.P, m.R, pi.detach(), sc.detach(), natural=())[fkey]
        res = (torch.einsum("...mn,...n->...m", F, w) - grad).norm(dim=-1) / grad.norm(dim=-1)
        assert res.max() < 1e-8, (metric, res.max())


def test_population_equals_single_learners():
    m = random_mdp(4, batch_shape=(3,), generator=torch.Generator().manual_seed(1))
    pol = SigmoidPolicy(4, population_shape=(3,), theta0=m.theta0)
    loss = ExactMetricLoss(pol, m.P, m.R, m.features, metric="nsg")
    opt = torch.optim.SGD(pol.parameters(), lr=0.1)
    for _ in range(5):
        _step(loss, opt)
    for i in range(3):
        p1 = SigmoidPolicy(4, theta0=m.theta0[i])
        l1 = ExactMetricLoss(p1, m.P[i], m.R[i], m.features[i], metric="nsg")
        o1 = torch.optim.SGD(p1.parameters(), lr=0.1)
        for _ in range(5):
            _step(l1, o1)
        torch.testing.assert_close(p1.theta.detach(), pol.theta.detach()[i], rtol=1e-10, atol=1e-12)


def test_plateau_on_kakade_two_state():
    """Fig 3.3: from θ0 = [1.4, -2.2], PG (α = 1) stays on the plateau R ≈ 1 for 300 steps while
    Kakade's NPG and NSG (α = 0.1) pass R > 1.9 within 100 steps."""
    m = kakade_two_state()
    hit = {}
    for metric, lr in [("identity", 1.0), ("kakade", 0.1), ("nsg", 0.1)]:
        pol = SigmoidPolicy(2, theta0=m.theta0)
        loss = ExactMetricLoss(pol, m.P, m.R, m.features, metric=metric)
        hist = train_online(loss, torch.optim.SGD(pol.parameters(), lr=lr), steps=300)
        R = hist["average_reward"]
        above = (R > 1.9).nonzero()
        hit[metric] = int(above[0]) if len(above) else None
    assert hit["identity"] is None
    assert hit["kakade"] is not None and hit["kakade"] < 100
    assert hit["nsg"] is not None and hit["nsg"] < 100


def test_logit_bound_is_kept_and_learners_at_the_bound_keep_learning():
    m = random_mdp(6, batch_shape=(8,), generator=torch.Generator().manual_seed(2))
    pol = SigmoidPolicy(6, population_shape=(8,), theta0=m.theta0)
    loss = ExactMetricLoss(
        pol, m.P, m.R, m.features, metric="kakade", step_rule="metric_length", logit_bound=10.0
    )
    hist = train_online(
        loss,
        torch.optim.SGD(pol.parameters(), lr=0.5),
        steps=200,
        record=("average_reward", "diverged"),
    )
    u = pol.logits(m.features, pol.theta.detach().unsqueeze(-2))
    assert u.abs().max() <= 10.0 + 1e-9
    assert (u.abs().amax(-1) > 9.99).any()  # the bound is active for some learner
    R = hist["average_reward"]
    assert (R[-1] >= R[0] - 1e-9).all()  # ascent continues despite the projection
    assert not hist["diverged"][-1].any()


def test_numerical_fault_is_contained():
    m = random_mdp(4, batch_shape=(3,), generator=torch.Generator().manual_seed(4))
    pol = SigmoidPolicy(4, population_shape=(3,), theta0=m.theta0)
    loss = ExactMetricLoss(pol, m.P, m.R, m.features, metric="nsg", logit_bound=None)
    opt = torch.optim.SGD(pol.parameters(), lr=0.1)
    with torch.no_grad():
        pol.theta[1] = torch.nan
    out = _step(loss, opt)
    assert out["diverged"].tolist() == [False, True, False]
    assert torch.isfinite(out["average_reward"][[0, 2]]).all()
    ref = SigmoidPolicy(4, population_shape=(3,), theta0=m.theta0)
    lref = ExactMetricLoss(ref, m.P, m.R, m.features, metric="nsg", logit_bound=None)
    _step(lref, torch.optim.SGD(ref.parameters(), lr=0.1))
    torch.testing.assert_close(pol.theta.detach()[[0, 2]], ref.theta.detach()[[0, 2]])


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"metric": "newton?"}, "metric"),
        ({"step_rule": "adam"}, "step_rule"),
        ({"logit_bound": -1.0}, "logit_bound"),
        ({"rcond": 0.0}, "rcond"),
        ({"coordinates": "polar"}, "coordinates"),
    ],
)
def test_bad_arguments(kwargs, field):
    m = random_mdp(3, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=field):
        ExactMetricLoss(SigmoidPolicy(3), m.P, m.R, m.features, **kwargs)


def test_bad_mdp_tensors():
    m = random_mdp(3, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="features"):
        ExactMetricLoss(SigmoidPolicy(3), m.P, m.R, m.features[:2])
    with pytest.raises(ValueError, match=r"^R"):
        ExactMetricLoss(SigmoidPolicy(3), m.P, m.R[..., :2], m.features)
    bad = m.P.clone()
    bad[0, 0] *= 2
    with pytest.raises(ValueError, match=r"^P"):
        ExactMetricLoss(SigmoidPolicy(3), bad, m.R, m.features)


def test_monotone_safeguard_keeps_learners_at_the_optimum():
    """NSG on Kakade's MDP runs into saturation (both logits grow along w = [1, 2]); the exact-R
    backtracking keeps R non-decreasing to rounding and the learner at R = 2."""
    m = kakade_two_state()
    pol = SigmoidPolicy(2, population_shape=(1,), theta0=m.theta0)
    loss = ExactMetricLoss(pol, m.P, m.R, m.features, metric="nsg")
    hist = train_online(
        loss,
        torch.optim.SGD(pol.parameters(), lr=0.1),
        steps=600,
        record=("average_reward", "rejected_steps"),
    )
    R = hist["average_reward"][:, 0]
    assert (R[1:] >= R[:-1] - 3e-12).all()
    assert R[-1] > 2 - 1e-9


def test_bad_max_backtracks():
    m = random_mdp(3, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="max_backtracks"):
        ExactMetricLoss(SigmoidPolicy(3), m.P, m.R, m.features, max_backtracks=-1)


def test_pseudo_newton_direction():
    """metric='newton': w = (-H̃)⁻¹∇R with -H̃ the spectral absolute value of -H (eigenvalue
    floor 1e-8·max); checked against an independent Hessian from finite differences of the exact
    gradient (central differences, h = 1e-5: error O(h²) ≈ 1e-10 relative)."""
    from torchrl_nsg.exact import pseudo_newton_direction

    m = random_mdp(4, batch_shape=(3,), generator=torch.Generator().manual_seed(8))
    pol = SigmoidPolicy(4, population_shape=(3,), theta0=m.theta0)
    loss = ExactMetricLoss(pol, m.P, m.R, m.features, metric="newton", coordinates="theta")
    _, grad, w = loss._analyze()

    def exact_grad(theta):
        pi, sc = pol.table(m.features, theta)
        return analyze(m.P, m.R, pi.detach(), sc.detach(), natural=())["policy_gradient"]

    theta = pol.theta.detach()
    h = 1e-5
    cols = []
    for k in range(4):
        e = torch.zeros(4, dtype=theta.dtype)
        e[k] = h
        cols.append((exact_grad(theta + e) - exact_grad(theta - e)) / (2 * h))
    H = torch.stack(cols, -1)
    H = 0.5 * (H + H.transpose(-1, -2))
    evals, evecs = torch.linalg.eigh(-H)
    ref = evecs @ (
        (evecs.transpose(-1, -2) @ grad.unsqueeze(-1)).squeeze(-1) / evals.abs()
    ).unsqueeze(-1)
    torch.testing.assert_close(w, ref.squeeze(-1), rtol=1e-6, atol=1e-9)
    w2, G = pseudo_newton_direction(H, grad)
    torch.testing.assert_close(
        torch.einsum("...ij,...j->...i", G, w2), grad, rtol=1e-10, atol=1e-14
    )
    assert (torch.linalg.eigvalsh(G) > 0).all()


def test_newton_learner_ascends():
    m = random_mdp(4, batch_shape=(8,), generator=torch.Generator().manual_seed(9))
    pol = SigmoidPolicy(4, population_shape=(8,), theta0=m.theta0)
    loss = ExactMetricLoss(pol, m.P, m.R, m.features, metric="newton")
    hist = train_online(loss, torch.optim.SGD(pol.parameters(), lr=0.5), steps=60)
    R = hist["average_reward"]
    assert (R[1:] >= R[:-1] - 1e-11).all()  # monotone safeguard
    assert R[-1].mean() > R[0].mean() + 0.05
