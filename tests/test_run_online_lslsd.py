"""run_online == Collector + LossModule + SGD for LSLSD-PG and model-free NSG, and their fault
containment on both faces.

The harness is tests/test_run_online.py's (3 learners, ``random_mdp(5)``, 1000 steps of T = 1
slices, the policy's draws from torch's global RNG in both faces, the env's from its own
generator): both faces call the same step body (``LSLSDPGLoss.step``, ``NSGLoss.step``) in the
same order, so θ and every buffer must agree to 1e-10 (in practice bit for bit; the only
difference allowed is SGD's θ − lr·(−ŵ) against the runner's θ + lr·ŵ, exact in IEEE
arithmetic).

Containment (issue 13): a non-finite observation of one learner flags that learner
``diverged`` (NaN estimate, zero actor step; the runner stops it) and leaves the others bit for
bit where a run without the fault leaves them.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from test_run_online import LR, N, S, _setup, assert_faces_agree

from torchrl_nsg.experiments._common import env_slices
from torchrl_nsg.objectives import LSLSDPGLoss, NSGLoss
from torchrl_nsg.training import ContinuingChains, run_online

#: loss factories ``policy -> loss`` (λ > 0 and forgetting, so every term of the recursions acts)
LOSSES: dict[str, Callable] = {
    "lslsd_none": lambda p: LSLSDPGLoss(p, baseline="none", lam=0.3, beta=0.99),
    "lslsd_b": lambda p: LSLSDPGLoss(p, baseline="b", lam=0.3, beta=0.99),
    "lslsd_b_star": lambda p: LSLSDPGLoss(p, baseline="b_star", lam=0.3, beta=0.99),
    "nsg_ls_iota1": lambda p: NSGLoss(p, estimator="least_squares", iota=1.0, beta=0.99),
    "nsg_ls_iota0": lambda p: NSGLoss(p, estimator="least_squares", iota=0.0, beta=0.99),
    "nsg_ls_b": lambda p: NSGLoss(p, estimator="least_squares", baseline="b", beta=0.99),
    "nsg_gradient_iota1": lambda p: NSGLoss(
        p, estimator="gradient", iota=1.0, alpha_w=0.05, normalize_step=True, lam=0.3
    ),
    "nsg_gradient_iota0": lambda p: NSGLoss(
        p, estimator="gradient", iota=0.0, alpha_w=0.05, normalize_step=True, lam=0.3
    ),
}
STEPS = 1000


@pytest.mark.parametrize("name", list(LOSSES))
def test_runner_equals_collector_loss_sgd(name: str) -> None:
    assert_faces_agree(LOSSES[name], STEPS)


# ----- containment -----------------------------------------------------------------------------
CONTAIN = ["lslsd_b_star", "lslsd_none", "nsg_ls_b", "nsg_gradient_iota1"]


class _SensorFault:
    """A FiniteMDPEnv whose observation of learner ``who`` is NaN after its step ``at`` (one
    corrupted reading: the chain itself goes on)."""

    def __init__(self, env, who: int, at: int) -> None:
        self.env, self.who, self.at, self.t = env, who, at, 0

    def reset_tensors(self, mask=None):
        return self.env.reset_tensors(mask)

    def get_run_state(self) -> dict:
        return {"env": self.env.get_run_state(), "t": self.t}

    def set_run_state(self, state: dict) -> None:
        self.env.set_run_state(state["env"])
        self.t = state["t"]

    def step_tensors(self, action):
        nobs, r, done, term = self.env.step_tensors(action)
        self.t += 1
        if self.t == self.at:
            nobs = nobs.clone()
            nobs[self.who] = float("nan")
        return nobs, r, done, term


def _per_learner_state(loss) -> dict[str, torch.Tensor]:
    """The floating buffers with a leading population dim (learners 0 and 2)."""
    return {
        k: v[[0, 2]]
        for k, v in loss.state_dict().items()
        if v.is_floating_point() and v.ndim >= 1 and v.shape[0] == N
    }


@pytest.mark.parametrize("name", CONTAIN)
def test_runner_contains_a_non_finite_observation(name: str) -> None:
    """Learner 1 reads a NaN observation after its 40th env step (the next observation of
    step t = 39, of 120): it is flagged diverged and keeps the θ it had before step 39; learners
    0 and 2 equal the fault-free run bit for bit."""
    _, env, policy, loss = _setup(LOSSES[name])
    _, env2, policy2, loss2 = _setup(LOSSES[name])
    record = {"theta": lambda: policy.theta}
    torch.manual_seed(5)
    out = run_online(_SensorFault(env, 1, 40), loss, steps=120, lr=LR, record=record)
    torch.manual_seed(5)
    clean = run_online(env2, loss2, steps=120, lr=LR)
    assert out["diverged"].tolist() == [False, True, False]
    assert not clean["diverged"].any()
    assert loss.faulted.tolist() == [False, True, False]
    assert not torch.isfinite(loss.direction()[1]).any()
    # θ of learner 1 (recorded before each step's update) moved up to step 38, then froze
    theta = out["theta"][:, 1]
    torch.testing.assert_close(theta[39:], theta[39:40].expand_as(theta[39:]), rtol=0, atol=0)
    assert (theta[39] != theta[38]).any()
    assert torch.isfinite(policy.theta).all()
    torch.testing.assert_close(policy.theta[[0, 2]], policy2.theta[[0, 2]], rtol=0, atol=0)
    ref = _per_learner_state(loss2)
    for key, v in _per_learner_state(loss).items():
        torch.testing.assert_close(v, ref[key], rtol=0, atol=0, msg=key)


@pytest.mark.parametrize("name", CONTAIN)
def test_forward_contains_a_non_finite_observation(name: str) -> None:
    """A collected slice with a NaN observation of learner 1 (at t = 5, and so the next
    observation at t = 4): no error, learner 1 diverged with a zero actor gradient, learners 0
    and 2 equal the fault-free slice's estimates bit for bit."""
    _, env, policy, _ = _setup(LOSSES[name])
    torch.manual_seed(3)
    with torch.no_grad():
        td = next(env_slices(env, policy, 20))
    bad = td.clone()
    bad["observation"][1, 5] = float("nan")
    bad["next", "observation"][1, 4] = float("nan")
    ref, loss = LOSSES[name](policy), LOSSES[name](policy)
    key = "pg_estimate" if name.startswith("lslsd") else "nsg_estimate"
    want = ref(td)[key]
    out = loss(bad)
    assert out["diverged"].tolist() == [False, True, False]
    assert torch.isfinite(want).all()
    torch.testing.assert_close(out[key][[0, 2]], want[[0, 2]], rtol=0, atol=0)
    policy.theta.grad = None
    out["loss_actor"].backward()
    assert torch.isfinite(policy.theta.grad).all()
    assert (policy.theta.grad[1] == 0).all()
    # the fault is permanent: later clean slices do not revive the learner
    assert loss(td)["diverged"].tolist() == [False, True, False]


def test_nsg_runner_refuses_a_separate_critic_basis() -> None:
    _, env, policy, _ = _setup(LOSSES["nsg_ls_iota1"])
    loss = NSGLoss(policy)
    loss.set_keys(lsd_observation="onehot", next_lsd_observation=("next", "onehot"))
    with pytest.raises(ValueError, match=r"^lsd_observation: "):
        run_online(env, loss, steps=2, lr=LR)


def test_runner_refuses_a_chain_shape_other_than_the_critics() -> None:
    from torchrl_nsg.envs import FiniteMDPEnv, random_mdp

    _, _, policy, _ = _setup(LOSSES["lslsd_b"])
    loss = LSLSDPGLoss(policy, baseline="b", chain_shape=(2,))
    mdp = random_mdp(S, batch_shape=(N,), generator=torch.Generator().manual_seed(0))
    env = FiniteMDPEnv.from_mdp(mdp, seed=1)  # one chain per learner, the critic expects two
    with pytest.raises(ValueError, match=r"^observation: chain shape"):
        run_online(env, loss, steps=2, lr=LR)


@pytest.mark.parametrize("name", CONTAIN)
def test_kill_and_resume_equals_uninterrupted(tmp_path, name: str) -> None:
    """A run with a faulted learner stopped after 25 of 60 steps and resumed from its
    checkpoint by new objects equals the uninterrupted run bit for bit (θ, every buffer, the
    diverged flags); loading a state into a loss that has already run works too."""
    make = LOSSES[name]

    def run(steps: int, **kwargs):
        _, env, policy, loss = _setup(make)
        out = run_online(_SensorFault(env, 1, 10), loss, steps=steps, lr=LR, **kwargs)
        return policy, loss, out

    torch.manual_seed(11)
    policy, loss, straight = run(60)
    ckpt = tmp_path / "run.pt"
    torch.manual_seed(11)
    run(25, checkpoint_path=ckpt, checkpoint_every=5)
    torch.manual_seed(999)
    p2, l2, resumed = run(60, checkpoint_path=ckpt)
    assert straight["diverged"].tolist() == resumed["diverged"].tolist() == [False, True, False]
    torch.testing.assert_close(p2.theta, policy.theta, rtol=0, atol=0)
    for key, ref in loss.state_dict().items():
        torch.testing.assert_close(
            l2.state_dict()[key], ref, rtol=0, atol=0, msg=key, equal_nan=True
        )
    # a loss that has run (its fault summary cached) takes another state: the summary follows
    _, _, _, fresh = _setup(make)
    loss.load_state_dict(fresh.state_dict())
    assert torch.equal(loss.estimate(), fresh.estimate())


@pytest.mark.parametrize("name", ["lslsd_b_star", "nsg_ls_iota1"])
def test_a_run_split_into_calls_equals_one_call(tmp_path, name: str) -> None:
    """Through ContinuingChains, 120 steps as calls of 50 + 40 + 30 equal one call of 120 bit
    for bit (θ, every buffer), also when the middle call writes a checkpoint that a new
    wrapper resumes; without the wrapper every call restarts the chains from s₀ (run_online's
    episodic default) and the run differs."""
    make = LOSSES[name]

    def run(pieces, wrap=True):
        torch.manual_seed(5)
        _, env, policy, loss = _setup(make)
        env = ContinuingChains(env) if wrap else env
        for k in pieces:
            run_online(env, loss, steps=k, lr=LR)
        return policy, loss

    p1, l1 = run([120])
    p2, l2 = run([50, 40, 30])
    torch.testing.assert_close(p2.theta, p1.theta, rtol=0, atol=0)
    for key, ref in l1.state_dict().items():
        torch.testing.assert_close(l2.state_dict()[key], ref, rtol=0, atol=0, msg=key)
    p3, _ = run([50, 40, 30], wrap=False)
    assert not torch.equal(p3.theta, p1.theta)
    # the wrapper's run state (checkpoints) carries the chains' current observation: killed at
    # step 60 of 120 and resumed by new objects, the run equals the straight one
    ckpt = tmp_path / "run.pt"
    torch.manual_seed(5)
    _, env, _, loss = _setup(make)
    run_online(ContinuingChains(env), loss, steps=60, lr=LR, checkpoint_path=ckpt,
               checkpoint_every=10)  # fmt: skip
    torch.manual_seed(77)
    _, env, p4, l4 = _setup(make)
    run_online(ContinuingChains(env), l4, steps=120, lr=LR, checkpoint_path=ckpt)
    torch.testing.assert_close(p4.theta, p1.theta, rtol=0, atol=0)
