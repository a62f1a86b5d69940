"""NAC's subspace solve (``NACLoss(basis=Q)``) against the full D×D LSTD-Q solve.

Data: Kakade's two-state MDP observed through random normalized n-dim features (figs 3.4/3.5),
a fixed sigmoid policy at the fig 3.2 start logits (1.4, −2.2), N learners with their own
features, C chains each. The basis is fig 3.4's: Q = blockdiag(orth Φᵀ, orth Φᵀ) ``[N, 2n, 4]``
(ψ(s, a) ∈ span{φ(s)} for the sigmoid policy), so Ã = QᵀAQ is 4×4.

Tolerances. Both losses accumulate the same increments; the subspace one rounds them in Q's
coordinates instead of the canonical ones, so Ã and QᵀAQ differ by a few ulps of the largest
entry times the number of steps (asserted 1e-12 relative; observed ≤ 9e-15 after 400 steps,
2 chains). At n = 2 (D = k = 4, A invertible) and n = 5 (D = 10, rank 4, the full solve's noise
outside span(Q) at ≤ 1.4e-15·σ_max, far below the 1e-10 cutoff) ŵ is determined by the
statistics to that error times the condition number of Ã (observed ≤ 270 after 400 steps at
β = .999): asserted 1e-8 relative to ‖ŵ‖, observed ≤ 4e-13. At n = 15 and n = 100 the full
solve's rounding noise (≤ 1e-15·σ_max after 400 steps) is still below the cutoff: asserted
1 − cos ≤ 1e-8 and ‖ŵ‖ equal to 1e-6 relative, observed 1 − cos ≤ 2e-16 and ≤ 1.3e-14.
"""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_nsg.envs.generators import kakade_two_state
from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.objectives.nac import NACLoss

DT = torch.float64


def features(N: int, n: int, seed: int) -> torch.Tensor:
    """``[N, 2, n]`` U[0, 1] entries, rows normalized (fig 3.4's features)."""
    g = torch.Generator().manual_seed(seed)
    phi = torch.rand(N, 2, n, generator=g, dtype=DT)
    return phi / phi.norm(dim=-1, keepdim=True)


def block_basis(phi: torch.Tensor) -> torch.Tensor:
    """Q = blockdiag(orth Φᵀ, orth Φᵀ) ``[N, 2n, 4]`` for ``phi [N, 2, n]``."""
    q, _ = torch.linalg.qr(phi.transpose(-1, -2))  # [N, n, 2]
    N, n, _ = q.shape
    Q = torch.zeros(N, 2 * n, 4, dtype=DT)
    Q[:, :n, :2] = q
    Q[:, n:, 2:] = q
    return Q


def policy_for(phi: torch.Tensor) -> SigmoidPolicy:
    """Sigmoid policy ``[N]`` at the minimum-norm θ with θᵀφ(sᵢ) = (1.4, −2.2)."""
    u = torch.tensor([1.4, -2.2], dtype=DT).expand(phi.shape[0], 2)
    gram = phi @ phi.transpose(-1, -2)
    theta0 = (phi.transpose(-1, -2) @ torch.linalg.solve(gram, u).unsqueeze(-1)).squeeze(-1)
    return SigmoidPolicy(phi.shape[-1], population_shape=(phi.shape[0],), theta0=theta0)


def trajectory(phi: torch.Tensor, policy: SigmoidPolicy, C: int, T: int, seed: int):
    """A ``[N, C, T]`` slice of the two-state MDP under the fixed ``policy``."""
    g = torch.Generator().manual_seed(seed)
    mdp = kakade_two_state()
    N = phi.shape[0]
    logit = (phi @ policy.theta.detach().unsqueeze(-1)).squeeze(-1)  # [N, 2]
    s = torch.zeros(N, C, dtype=torch.long)
    idx = torch.arange(N)[:, None].expand(N, C)
    states, actions, rewards, nexts = [], [], [], []
    for _ in range(T):
        p_self = torch.sigmoid(logit[idx, s])
        a = (torch.rand(N, C, generator=g, dtype=DT) > p_self).long()
        s2 = torch.multinomial(mdp.P[s, a].reshape(-1, 2), 1, generator=g).reshape(N, C)
        states.append(s)
        actions.append(a)
        rewards.append(mdp.R[s, a, s2])
        nexts.append(s2)
        s = s2
    st, nx = torch.stack(states, -1), torch.stack(nexts, -1)
    return TensorDict(
        {
            "observation": phi[idx[..., None].expand(N, C, T), st],
            "action": torch.stack(actions, -1),
            ("next", "reward"): torch.stack(rewards, -1).unsqueeze(-1),
            ("next", "observation"): phi[idx[..., None].expand(N, C, T), nx],
        },
        batch_size=[N, C, T],
    )


def pair(phi, **kw):
    policy = policy_for(phi)
    full = NACLoss(policy, gamma=0.9, **kw)
    sub = NACLoss(policy, gamma=0.9, basis=block_basis(phi), **kw)
    return policy, full, sub


@pytest.mark.parametrize("n,lam", [(2, 0.0), (5, 0.0), (5, 0.6)])
def test_equal_to_full_solve_when_well_determined(n, lam):
    phi = features(3, n, seed=n)
    policy, full, sub = pair(phi, lam=lam, beta=0.999, update_every=50)
    td = trajectory(phi, policy, C=2, T=400, seed=7)
    out_f, out_s = full(td), sub(td)
    w_f, w_s = out_f["npg_estimate"], out_s["npg_estimate"]
    assert bool((w_f.norm(dim=-1) > 1e-3).all())
    err = ((w_f - w_s).norm(dim=-1) / w_f.norm(dim=-1)).max()
    assert err <= 1e-8, err
    torch.testing.assert_close(out_s["value_weights"], out_f["value_weights"], rtol=1e-8, atol=1e-9)
    torch.testing.assert_close(out_s["direction"], out_f["direction"], rtol=1e-8, atol=1e-9)
    # the reduced statistics are QᵀAQ, Qᵀb of the full ones; rank: min(D, 4) = 4 both
    Q = sub.basis
    torch.testing.assert_close(sub.A, Q.transpose(-1, -2) @ full.A @ Q, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(sub.b, (full.b.unsqueeze(-2) @ Q).squeeze(-2), rtol=1e-12, atol=0)
    assert sub.A.shape == (3, 4, 4) and out_s["rank"].tolist() == [4, 4, 4]
    assert out_f["rank"].tolist() == [4, 4, 4]


@pytest.mark.parametrize("n", [15, 100])
def test_direction_equal_to_full_solve_at_redundant_features(n):
    phi = features(2, n, seed=n)
    policy, full, sub = pair(phi, beta=0.999, update_every=400)
    td = trajectory(phi, policy, C=1, T=400, seed=3)
    w_f, w_s = full(td)["npg_estimate"], sub(td)["npg_estimate"]
    cos = (w_f * w_s).sum(-1) / (w_f.norm(dim=-1) * w_s.norm(dim=-1))
    assert bool((1 - cos <= 1e-8).all()), 1 - cos
    torch.testing.assert_close(w_s.norm(dim=-1), w_f.norm(dim=-1), rtol=1e-6, atol=0)
    # ŵ ∈ span{φ(s₁), φ(s₂)} exactly in the subspace solve
    q = block_basis(phi)[:, :n, :2]
    resid = w_s - (q @ (q.transpose(-1, -2) @ w_s.unsqueeze(-1))).squeeze(-1)
    assert float(resid.norm(dim=-1).max()) <= 1e-12 * float(w_s.norm(dim=-1).max())


def test_per_step_with_angle_equals_full_and_stepwise_equals_one_slice():
    """Per-step solves with Peters' angle criterion (fig 3.4's setting) at n = 5: the update
    decisions and directions of full and subspace NAC agree step by step on the same (open-loop)
    data (no exactly-zero ŵ reaches the angle test here), and the subspace loss
    fed T = 1 slices gives the statistics of one [N, C, T] slice (rounding only, 1e-12)."""
    phi = features(4, 5, seed=11)
    policy, full, sub = pair(phi, beta=0.999, update_every=1, angle=math.pi / 180)
    one = NACLoss(
        policy, gamma=0.9, beta=0.999, update_every=1, angle=math.pi / 180, basis=block_basis(phi)
    )
    td = trajectory(phi, policy, C=1, T=200, seed=5)
    n_upd = torch.zeros(4, dtype=torch.long)
    for t in range(200):
        sl = td[..., t : t + 1]
        of, os_ = full(sl), sub(sl)
        assert torch.equal(of["updated"], os_["updated"])
        torch.testing.assert_close(os_["direction"], of["direction"], rtol=1e-8, atol=1e-10)
        n_upd += os_["n_updates"]
    assert int(n_upd.sum()) > 0
    out = one(td)
    torch.testing.assert_close(one.A, sub.A, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(one.b, sub.b, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(out["npg_estimate"], sub.x[..., :5], rtol=1e-9, atol=1e-12)
    assert torch.equal(out["n_updates"], n_upd)


def test_shared_basis_equals_per_learner_and_state_dict_round_trip():
    phi = features(1, 5, seed=2).expand(3, 2, 5).contiguous()
    policy = policy_for(phi)
    Q = block_basis(phi)
    a = NACLoss(policy, gamma=0.9, beta=0.999, update_every=10, basis=Q)
    b = NACLoss(policy, gamma=0.9, beta=0.999, update_every=10, basis=Q[0])
    td = trajectory(phi, policy, C=1, T=60, seed=9)
    torch.testing.assert_close(a(td)["npg_estimate"], b(td)["npg_estimate"], rtol=0, atol=0)
    c = NACLoss(policy, gamma=0.9, beta=0.999, update_every=10, basis=Q)
    c.load_state_dict(a.state_dict())
    torch.testing.assert_close(c.A, a.A, rtol=0, atol=0)
    torch.testing.assert_close(c.basis, a.basis, rtol=0, atol=0)


def test_bad_basis_refused():
    phi = features(3, 5, seed=4)
    policy = policy_for(phi)
    Q = block_basis(phi)
    bad = [
        Q.float().numpy(),  # not a tensor
        Q[:, :, :0],  # k = 0
        Q[:, :9],  # wrong D
        Q[:2],  # wrong population
        Q * 2.0,  # not orthonormal
        torch.full_like(Q, float("nan")),
        torch.ones(3, 10, 4, dtype=torch.long),
    ]
    for basis in bad:
        with pytest.raises(ValueError, match="basis"):
            NACLoss(policy, basis=basis)
    # orthonormal but missing φ(s) directions: refused at the first slice, before any update
    q, _ = torch.linalg.qr(
        torch.randn(3, 10, 4, dtype=DT, generator=torch.Generator().manual_seed(0))
    )
    loss = NACLoss(policy, basis=q)
    with pytest.raises(ValueError, match="basis: does not span"):
        loss(trajectory(phi, policy, C=1, T=3, seed=1))
    assert int(loss.steps) == 0


def test_float32_basis_is_accepted_with_its_precision():
    """A float32 Q (orthonormal to ~1e-7) passes the checks at 1000 ulps of float32 and gives the
    float64 Q's estimate to float32 accuracy (asserted 1e-5 relative, observed 1.4e-8)."""
    phi = features(2, 5, seed=6)
    policy = policy_for(phi)
    Q = block_basis(phi)
    a = NACLoss(policy, gamma=0.9, beta=0.999, update_every=100, basis=Q)
    b = NACLoss(policy, gamma=0.9, beta=0.999, update_every=100, basis=Q.float())
    td = trajectory(phi, policy, C=1, T=100, seed=8)
    wa, wb = a(td)["npg_estimate"], b(td)["npg_estimate"]
    assert float(((wa - wb).norm(dim=-1) / wa.norm(dim=-1)).max()) <= 1e-5
