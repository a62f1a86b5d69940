"""NAC's deferred rank-one updates against the per-step LSTD-Q(λ) recursion.

``PerStepNAC`` (``tests/nac_reference.py``) is the per-step recursion as ``NACLoss`` ran it
before the deferral (A := βA + z(x − γx̃)ᵀ/C and b := βb + mean_c z r at every step, Peters et
al. 2003, Table 1 in the module docstring's reading). The deferred loss must give the same
statistics, traces, solutions, update decisions and directions, for T = 1 slices and long
slices, blocks shorter and longer than the slices, several chains per learner, done/terminated
flags, the angle criterion, and across a ``state_dict`` round trip in the middle of a block.

Tolerances. The fold A := β^k A + Σ_j β^{k−1−j} z_j d_jᵀ differs from the recursion only by the
order of the floating-point sums and by β^k computed as one power instead of k products: each
entry of A, b is a sum of at most a few hundred terms, so the difference is a few hundred ulps
of the largest term at most; we assert ``rtol = 1e-12`` with an absolute floor of 1e-12 of the
largest entry (entries that cancel to ~0 have no relative accuracy in either computation).
Observed over all cases below: max |ΔA| / max |A| and max |Δb| / max |b| ≤ 1.6e-15. The
solutions [ŵ; v̂] = A⁺b (and the directions, sums of them) inherit that relative error times
the condition number of A on its numerical range (one-hot features of 4 states, D = 8; at
β = 0 A is a one-step statistic of low rank): asserted to 1e-9 relative to their largest
entry, observed ≤ 6e-15.
"""

from __future__ import annotations

import pytest
import torch
from nac_reference import PerStepNAC
from stream_helpers import small_slice
from test_value_critic import GAMMA, L, S

from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.objectives.nac import DEFAULT_NAC_MAX_PENDING, NACLoss


def close(actual: torch.Tensor, expected: torch.Tensor, rtol: float, name: str) -> None:
    """``actual == expected`` to ``rtol`` with an absolute floor of ``rtol · max|expected|``
    (NaN positions must agree)."""
    scale = expected[torch.isfinite(expected)].abs().max().item() if expected.numel() else 0.0
    torch.testing.assert_close(
        actual, expected, rtol=rtol, atol=rtol * scale, equal_nan=True, msg=name
    )


def assert_matches(new: NACLoss, ref: NACLoss) -> None:
    """State dicts (taken flushed) equal: A, b to 1e-12; traces, counters, ranks exactly;
    solutions to 1e-9 (module docstring of this file)."""
    sn, sr = new.state_dict(), ref.state_dict()
    assert sn.keys() == sr.keys()
    for k in sr:
        if k in ("A", "b"):
            close(sn[k], sr[k], 1e-12, k)
        elif k in ("x", "w_ref"):
            close(sn[k], sr[k], 1e-9, k)
        else:
            assert torch.equal(sn[k], sr[k]), k


def with_done(td):
    """Episode ends at a few (learner, chain, t) places, terminal at half of them."""
    td = td.clone()
    T = td.batch_size[-1]
    done = torch.zeros(*td.batch_size, 1, dtype=torch.bool)
    for i, (learner, chain, t) in enumerate(((0, 1, 4), (1, 0, 9), (2, 2, 20), (0, 0, 21))):
        done[learner, chain, t % T] = True
        if i % 2 == 0:
            done[learner, chain, (t + 37) % T] = True
    term = done.clone()
    term[1] = False  # learner 1's episodes are truncated: the bootstrap stays
    td["next", "done"] = done
    td["next", "terminated"] = term
    return td


VARIANTS = {
    "every_3": dict(lam=0.6, beta=0.95, update_every=3),
    "every_1": dict(lam=0.6, beta=0.95, update_every=1),
    "every_40_beta0": dict(lam=0.6, beta=0.0, update_every=40),
    "done_only": dict(lam=0.6, beta=0.9, update_every=None, done=True),
    "every_5_done": dict(lam=0.3, beta=0.99, update_every=5, done=True),
    "every_2_angle": dict(lam=0.6, beta=0.95, update_every=2, angle=0.2),
    "done_only_angle": dict(lam=0.6, beta=0.9, update_every=None, done=True, angle=1.0),
    "long_block": dict(lam=0.6, beta=0.999, update_every=None, done=True),
}


def make(policy, name: str, cls=NACLoss, **extra) -> NACLoss:
    kw = dict(VARIANTS[name])
    kw.pop("done", None)
    return cls(policy, gamma=GAMMA, **kw, **extra)


@pytest.fixture(scope="module")
def data():
    """3 learners × 5 chains × 300 steps (longer than a 256-step block)."""
    policy, _, td = small_slice(steps=300)
    return policy, td, with_done(td)


def run(loss: NACLoss, td, cut: int | None):
    """Feed ``td`` whole (``cut=None``), as T = 1 slices (``cut=1``) or in slices of ``cut``;
    returns (Σ directions, Σ update counts, last output)."""
    T = td.batch_size[-1]
    width = T if cut is None else cut
    total, count, out = 0.0, 0, None
    for start in range(0, T, width):
        out = loss(td[..., start : start + width])
        total = total + out["direction"]
        count = count + out["n_updates"]
    return total, count, out


@pytest.mark.parametrize("cut", [1, 23, None], ids=["T1", "T23", "whole"])
@pytest.mark.parametrize("max_pending", [7, DEFAULT_NAC_MAX_PENDING])
@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_deferred_equals_per_step(data, name, max_pending, cut):
    policy, plain, done_td = data
    td = done_td if VARIANTS[name].get("done") else plain
    if cut == 1 and name != "long_block":
        td = td[..., :120]  # T = 1 slices cost a forward call each; all candidates are early
    if name == "long_block":  # one episode end per learner, late: a 256-step block fills
        td = td.clone()
        td["next", "done"].zero_()
        td["next", "done"][:, 0, 280] = True
        td["next", "terminated"] = td["next", "done"].clone()
    new = make(policy, name, max_pending=max_pending)
    ref = make(policy, name, cls=PerStepNAC)
    tn, cn, on = run(new, td, cut)
    tr, cr, orf = run(ref, td, cut)
    assert torch.equal(cn, cr)
    assert (cr > 0).any()
    close(tn, tr, 1e-9, "direction")
    for key in ("npg_estimate", "value_weights"):
        close(on[key], orf[key], 1e-9, key)
    assert torch.equal(on["rank"], orf["rank"])
    assert torch.equal(on["diverged"], orf["diverged"])
    assert_matches(new, ref)


def test_reading_statistics_folds_pending_steps(data):
    """Between solves the increments wait (the raw buffer is stale); ``loss.A``/``loss.b``,
    ``flush()`` and ``state_dict()`` all see the per-step recursion's values."""
    policy, td, _ = data
    new = NACLoss(policy, gamma=GAMMA, lam=0.6, beta=0.95, update_every=100, max_pending=64)
    ref = PerStepNAC(policy, gamma=GAMMA, lam=0.6, beta=0.95, update_every=100)
    for t in range(10):
        new(td[..., t : t + 1])
        ref(td[..., t : t + 1])
    assert (new._buffers["A"] == 0).all()  # nothing folded yet: no per-step pass over A
    close(new.A, ref.A, 1e-12, "A")  # the attribute read folds ...
    assert not (new._buffers["A"] == 0).all()  # ... in place
    for t in range(10, 15):
        new(td[..., t : t + 1])
        ref(td[..., t : t + 1])
    close(new.b, ref.b, 1e-12, "b")
    new(td[..., 15:17])
    ref(td[..., 15:17])
    new.flush()
    close(new._buffers["A"], ref.A, 1e-12, "A")
    new(td[..., 17:18])
    ref(td[..., 17:18])
    close(new.state_dict()["A"], ref.state_dict()["A"], 1e-12, "A")
    assert set(new.state_dict()) == set(ref.state_dict())  # the block is not checkpointed


@pytest.mark.parametrize("name", ["done_only", "every_2_angle", "long_block"])
def test_state_dict_round_trip_mid_block(data, name):
    """A checkpoint taken with steps pending (T = 1 slices, 256-step blocks), loaded into a
    fresh loss that then continues, equals the uninterrupted per-step recursion."""
    policy, plain, done_td = data
    td = done_td if VARIANTS[name].get("done") else plain
    td = td[..., :60]
    if name == "long_block":
        td = td.clone()
        td["next", "done"].zero_()
        td["next", "done"][:, 0, 50] = True
    ref = make(policy, name, cls=PerStepNAC)
    tr, cr, _ = run(ref, td, 1)
    first = make(policy, name, max_pending=DEFAULT_NAC_MAX_PENDING)
    t1, c1, _ = run(first, td[..., :13], 1)
    assert first._n_pending > 0  # the checkpoint is taken in the middle of a block
    state = first.state_dict()
    assert first._n_pending == 0
    resumed = make(policy, name, max_pending=DEFAULT_NAC_MAX_PENDING)
    resumed.load_state_dict(state)
    t2, c2, _ = run(resumed, td[..., 13:], 1)
    assert torch.equal(c1 + c2, cr)
    close(t1 + t2, tr, 1e-9, "direction")
    assert_matches(resumed, ref)
    # loading replaces pending steps of the loss it is loaded into
    busy = make(policy, name, max_pending=DEFAULT_NAC_MAX_PENDING)
    run(busy, td[..., :5], 1)
    busy.load_state_dict(state)
    run(busy, td[..., 13:], 1)
    assert_matches(busy, ref)


def test_single_learner_without_population_dim(data):
    policy, td, _ = data
    single = SigmoidPolicy(S, theta0=policy.theta[1].detach())
    new = NACLoss(single, gamma=GAMMA, lam=0.6, beta=0.95, update_every=50, max_pending=16)
    ref = PerStepNAC(single, gamma=GAMMA, lam=0.6, beta=0.95, update_every=50)
    tn, cn, _ = run(new, td[1, :, :120], 10)
    tr, cr, _ = run(ref, td[1, :, :120], 10)
    assert cn == cr == 2
    close(tn, tr, 1e-9, "direction")
    assert_matches(new, ref)


@pytest.mark.parametrize("where", ["reward", "observation"])
def test_fault_is_contained_to_one_learner(data, where):
    """A NaN in one learner's reward (b) or observation (z, d: A) inside a deferred block
    leaves the other learners equal to the per-step recursion and marks that one diverged."""
    policy, _, td = data
    td = td[..., :60]
    bad = td.clone()
    if where == "reward":
        bad["next", "reward"][1, 0, 3] = float("nan")
    else:
        bad["observation"][1, 2, 7, 0] = float("nan")
    ref = make(policy, "done_only", cls=PerStepNAC)
    _, cr, _ = run(ref, td, None)
    new = make(policy, "done_only", max_pending=DEFAULT_NAC_MAX_PENDING)
    _, cn, on = run(new, bad, None)
    assert on["diverged"].tolist() == [False, True, False]
    assert torch.equal(cn[[0, 2]], cr[[0, 2]])
    for k in ("A", "b"):
        close(getattr(new, k)[[0, 2]], getattr(ref, k)[[0, 2]], 1e-12, k)
    close(new.x[[0, 2]], ref.x[[0, 2]], 1e-9, "x")
    assert not torch.isfinite(new.x[1]).all()
    policy.theta.grad = None
    on["loss_actor"].backward()
    assert torch.isfinite(policy.theta.grad).all()
    assert (policy.theta.grad[1] == 0).all()


@pytest.mark.parametrize("value", [0, -3, 2.5, True, None])
def test_bad_max_pending(value):
    policy = SigmoidPolicy(S, population_shape=(L,))
    with pytest.raises(ValueError, match=r"^max_pending"):
        NACLoss(policy, max_pending=value)


def test_default_folds_every_step(data):
    """``max_pending = 1`` (the default) folds at every step: the raw buffer is current."""
    policy, td, _ = data
    new = NACLoss(policy, gamma=GAMMA, lam=0.6, beta=0.95, update_every=100)
    ref = PerStepNAC(policy, gamma=GAMMA, lam=0.6, beta=0.95, update_every=100)
    assert new.max_pending == 1
    for t in range(5):
        new(td[..., t : t + 1])
        ref(td[..., t : t + 1])
        assert new._n_pending == 0
        close(new._buffers["A"], ref.A, 1e-12, "A")
