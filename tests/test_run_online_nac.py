"""run_online (the per-step face) == Collector + LossModule + SGD (the TorchRL face) for NAC and
extended NTD.

The harness of ``tests/test_run_online.py``: three learners on ``random_mdp(5)`` (one-hot
features, d = e = 5), 1000 steps, T = 1 slices under the Collector, the same seeds in both. Both
faces run the same ``step`` (for NAC: the recursion, the deferred folds and, at each candidate,
the fold, the SVD solve and the angle test; for extended NTD: NTD's step with the baseline
adjuster beside it), so θ and every buffer of the state dict must agree to 1e-10 (the only
allowed difference is the order of SGD's θ − lr·(−ŵ) against the runner's θ + lr·ŵ, exact in
IEEE arithmetic: in practice they agree bit for bit).

NAC's settings: a solve at every step (the thesis's fig 3.4 schedule), with Peters' angle
criterion, deferred folds (a candidate every 10 steps, blocks of 4), and the subspace solve on a
rotated full basis (k = D: the span check passes and every statistic goes through the ``basis``
coordinates) with deferred folds (a candidate every 3 steps, blocks of 2). Extended NTD: the learned
B̂ (Fig. 3.9) with and without a baseline trace (λ_b = 0 takes its own short path); the
analytic b₂ needs the Gaussian policy and is covered by ``tests/test_extended_ntd.py``.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from test_run_online import LR, STEPS, N, S, _setup, assert_faces_agree

from torchrl_nsg.objectives import ExtendedNTDLoss, NACLoss
from torchrl_nsg.training import run_online


def _rotation(dim: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(dim, dim, generator=g, dtype=torch.float64))
    return q


LOSSES: dict[str, Callable] = {
    "nac_every_step": lambda p: NACLoss(p, gamma=0.9, lam=0.5, beta=0.99, update_every=1),
    "nac_every_step_angle": lambda p: NACLoss(
        p, gamma=0.9, lam=0.0, beta=0.999, update_every=1, angle=0.2
    ),
    "nac_deferred": lambda p: NACLoss(
        p, gamma=0.9, lam=0.5, beta=0.99, update_every=10, max_pending=4
    ),
    "nac_basis_deferred": lambda p: NACLoss(
        p, gamma=0.9, lam=0.5, beta=0.99, update_every=3, max_pending=2, basis=_rotation(2 * S, 7)
    ),
    "extended_ntd": lambda p: ExtendedNTDLoss(
        p, gamma=0.9, lam_w=0.5, beta=0.99, alpha_w=0.05, alpha_b=0.02, lam_b=0.5
    ),
    "extended_ntd_lam_b0": lambda p: ExtendedNTDLoss(
        p, gamma=0.9, lam_w=0.0, alpha_w=0.05, alpha_b=0.05, lam_b=0.0, normalize_step=True
    ),
}


@pytest.mark.parametrize("name", list(LOSSES))
def test_runner_equals_collector_loss_sgd(name: str) -> None:
    _, l_new = assert_faces_agree(LOSSES[name], STEPS)
    if name.startswith("nac"):
        assert int(l_new.steps) == STEPS
        assert (l_new.rank > 0).all()  # solves happened


def test_nac_runner_direction_is_the_step_update() -> None:
    """Under the runner NAC's direction after a step is that step's ŵ on an update step and 0
    otherwise (θ moves only at updates: every 10th step here)."""
    _, env, policy, loss = _setup(LOSSES["nac_deferred"])
    torch.manual_seed(123)
    thetas = run_online(env, loss, steps=30, lr=LR, record={"theta": lambda: policy.theta})["theta"]
    moved = (thetas[1:] - thetas[:-1]).abs().amax((-1, -2)) > 0
    assert moved.nonzero().flatten().tolist() == [9, 19, 29]
    # the last update moved θ by exactly lr·ŵ of the last solve
    torch.testing.assert_close(thetas[-1] - thetas[-2], LR * loss.x[..., :S], rtol=0, atol=1e-14)
    assert loss._n_pending == 0 and int(loss.steps) == 30
    assert N == loss.x.shape[0]
