"""run_online (the per-step face) == Collector + LossModule + SGD (the TorchRL face).

Both faces call the same per-transition recursion (``StreamingLoss.step``), the policy draws its
actions from torch's global RNG in both and the env from its own generator, so over 1000 steps
of T = 1 slices the two must give the same θ and the same estimator state up to rounding
(1e-10: the only differences allowed are the order of floating-point operations in SGD's update
θ − lr·(−ŵ) against θ + lr·ŵ, exact in IEEE arithmetic, so in practice they agree bit for bit).

Also here: checkpoint/resume of run_online (kill after k steps, resume = uninterrupted run, bit
for bit), the config binding of its checkpoints, per-learner step sizes and divergence
containment.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from torchrl.collectors import Collector

from torchrl_nsg.envs import FiniteMDPEnv, random_mdp
from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.objectives import NTDLoss
from torchrl_nsg.training import run_online, train_online

N, S, STEPS, LR = 3, 5, 1000, 0.05

#: loss factories ``policy -> loss`` of every streaming estimator run by both faces.
LOSSES: dict[str, Callable[[SigmoidPolicy], torch.nn.Module]] = {
    "ntd_gradient": lambda p: NTDLoss(p, gamma=0.9, lam_w=0.5, beta=0.99, alpha_w=0.05),
    "ntd_gradient_iota": lambda p: NTDLoss(p, gamma=0.9, lam_w=0.5, iota=0.3, alpha_w=0.05),
    "ntd_per_learner": lambda p: NTDLoss(
        p, gamma=0.9, lam_w=[0.0, 0.5, 0.9], beta=[1.0, 0.99, 0.9], alpha_w=[0.05, 0.1, 0.02]
    ),
    "ntd_least_squares": lambda p: NTDLoss(
        p, gamma=0.9, lam_w=0.5, beta=0.99, estimator="least_squares"
    ),
    "ntd_normalized": lambda p: NTDLoss(
        p, gamma=0.9, lam_w=0.5, alpha_w=0.05, normalize_step=True, norm_forgetting=0.99
    ),
}


def _setup(make_loss, seed: int = 0):
    mdp = random_mdp(S, batch_shape=(N,), generator=torch.Generator().manual_seed(seed))
    env = FiniteMDPEnv.from_mdp(mdp, seed=seed + 1)
    policy = SigmoidPolicy(S, population_shape=(N,), theta0=mdp.theta0)
    return mdp, env, policy, make_loss(policy)


def _by_collector(make_loss, steps: int):
    _, env, policy, loss = _setup(make_loss)
    collector = Collector(
        env,
        policy,
        frames_per_batch=N,
        total_frames=N * steps,
        auto_register_policy_transforms=False,
    )
    torch.manual_seed(123)
    opt = torch.optim.SGD(policy.parameters(), lr=LR)
    try:
        train_online(loss, opt, steps=steps, data=collector, record=())
    finally:
        collector.shutdown()
    return policy, loss


def _by_runner(make_loss, steps: int, **kwargs):
    _, env, policy, loss = _setup(make_loss)
    torch.manual_seed(123)
    out = run_online(env, loss, steps=steps, lr=LR, **kwargs)
    return policy, loss, out


def assert_faces_agree(make_loss, steps: int = STEPS):
    """Run ``make_loss`` through both faces for ``steps`` steps and assert they agree: no
    divergence, θ moved, θ, every state_dict entry (same keys) and the runner-read direction
    equal to 1e-10. Returns the runner's ``(policy, loss)``."""
    p_ref, l_ref = _by_collector(make_loss, steps)
    p_new, l_new, out = _by_runner(make_loss, steps)
    assert not out["diverged"].any()
    # the policy moved (the comparison is not between two unchanged θ0)
    assert (p_new.theta - _setup(make_loss)[2].theta).abs().max() > 1e-3
    torch.testing.assert_close(p_new.theta, p_ref.theta, rtol=0, atol=1e-10)
    s_ref, s_new = l_ref.state_dict(), l_new.state_dict()
    assert s_new.keys() == s_ref.keys()
    for key, ref in s_ref.items():
        torch.testing.assert_close(s_new[key], ref, rtol=0, atol=1e-10, msg=key)
    # the per-step direction read by the runner is the forward face's
    torch.testing.assert_close(l_new.direction(), l_ref.direction(), rtol=0, atol=1e-10)
    return p_new, l_new


@pytest.mark.parametrize("name", list(LOSSES))
def test_runner_equals_collector_loss_sgd(name: str) -> None:
    assert_faces_agree(LOSSES[name])


def test_records_per_learner_rate_and_steps() -> None:
    _, env, policy, loss = _setup(LOSSES["ntd_gradient"])
    theta0 = policy.theta.detach().clone()
    lr = torch.tensor([0.0, 0.05, 0.1])
    out = run_online(
        env,
        loss,
        steps=30,
        lr=lr,
        record={"theta": lambda: policy.theta, "w": loss.direction},
        record_every=10,
    )
    assert out["step"].tolist() == [0, 10, 20, 30]
    assert out["theta"].shape == (4, N, S)
    torch.testing.assert_close(out["theta"][0], theta0, rtol=0, atol=0)
    # learner 0 has α = 0: θ stays at θ0 while its estimate moves
    torch.testing.assert_close(policy.theta[0], theta0[0], rtol=0, atol=0)
    assert loss.w[0].abs().max() > 0
    assert (policy.theta[1:] - theta0[1:]).abs().max() > 0


def test_divergence_is_contained() -> None:
    """A learner whose estimate becomes NaN takes no step from then on and is flagged; the
    others are bit for bit what they are in a run without the fault."""
    _, env, policy, loss = _setup(LOSSES["ntd_gradient"])
    _, env2, policy2, loss2 = _setup(LOSSES["ntd_gradient"])
    torch.manual_seed(1)
    run_online(env, loss, steps=20, lr=LR)
    torch.manual_seed(1)
    run_online(env2, loss2, steps=20, lr=LR)
    loss.w[1] = float("nan")
    frozen = policy.theta[1].detach().clone()
    torch.manual_seed(2)
    out = run_online(env, loss, steps=50, lr=LR)
    torch.manual_seed(2)
    run_online(env2, loss2, steps=50, lr=LR)
    assert out["diverged"].tolist() == [False, True, False]
    torch.testing.assert_close(policy.theta[1], frozen, rtol=0, atol=0)
    torch.testing.assert_close(policy.theta[[0, 2]], policy2.theta[[0, 2]], rtol=0, atol=0)


def test_kill_and_resume_equals_uninterrupted(tmp_path) -> None:
    """A run stopped after 25 of 60 steps (its last checkpoint at step 25) and resumed by new
    objects built from the same config, under another global RNG state, equals the
    uninterrupted run bit for bit: θ, the estimator's buffers and the records."""
    make = LOSSES["ntd_gradient"]
    cfg = {"algo": "ntd", "steps": 60}

    def run(steps: int, **kwargs):
        _, env, policy, loss = _setup(make)
        rec = {"w": loss.direction, "theta": lambda: policy.theta}
        return policy, loss, run_online(env, loss, steps=steps, lr=LR, record=rec, **kwargs)

    torch.manual_seed(123)
    policy, loss, straight = run(60, record_every=7)
    ckpt = tmp_path / "run.pt"
    torch.manual_seed(123)
    run(25, record_every=7, checkpoint_path=ckpt, checkpoint_every=5, config=cfg)
    torch.manual_seed(999)  # a new process: the global RNG comes from the checkpoint
    p2, l2, resumed = run(60, record_every=7, checkpoint_path=ckpt, config=cfg)
    torch.testing.assert_close(p2.theta, policy.theta, rtol=0, atol=0)
    for key, ref in loss.state_dict().items():
        torch.testing.assert_close(l2.state_dict()[key], ref, rtol=0, atol=0, msg=key)
    assert resumed["step"].tolist() == straight["step"].tolist()
    torch.testing.assert_close(resumed["theta"], straight["theta"], rtol=0, atol=0)
    torch.testing.assert_close(resumed["w"], straight["w"], rtol=0, atol=0)


def test_checkpoint_bound_to_config_and_length(tmp_path) -> None:
    make = LOSSES["ntd_gradient"]
    ckpt = tmp_path / "run.pt"
    _by_runner(make, 20, checkpoint_path=ckpt, config={"lr": 0.05})
    _, env, _, loss = _setup(make)
    with pytest.raises(ValueError, match=r"^checkpoint_path: .*another config"):
        run_online(env, loss, steps=40, lr=LR, checkpoint_path=ckpt, config={"lr": 0.1})
    with pytest.raises(ValueError, match=r"^steps: .*shorter"):
        run_online(env, loss, steps=10, lr=LR, checkpoint_path=ckpt, config={"lr": 0.05})
    # resume=False starts afresh (and overwrites the checkpoint with this config's)
    out = run_online(
        env, loss, steps=5, lr=LR, checkpoint_path=ckpt, config={"lr": 0.1}, resume=False
    )
    assert out["step"].tolist() == list(range(6))  # a fresh run: steps 0..5
    assert torch.load(ckpt, weights_only=False)["step"] == 5


def test_train_online_refuses_to_resume_a_stream(tmp_path) -> None:
    _, env, policy, loss = _setup(LOSSES["ntd_gradient"])
    collector = Collector(
        env, policy, frames_per_batch=N, total_frames=-1, auto_register_policy_transforms=False
    )
    opt = torch.optim.SGD(policy.parameters(), lr=LR)
    ckpt = tmp_path / "c.pt"
    try:
        train_online(loss, opt, steps=3, data=collector, checkpoint_path=ckpt, record=())
        with pytest.raises(ValueError, match=r"^data: "):
            train_online(loss, opt, steps=6, data=collector, checkpoint_path=ckpt, record=())
    finally:
        collector.shutdown()


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"steps": -1}, "steps"),
        ({"steps": 1.5}, "steps"),
        ({"lr": float("nan")}, "lr"),
        ({"lr": -0.1}, "lr"),
        ({"lr": [0.1, 0.2]}, "lr"),
        ({"record_every": 0}, "record_every"),
        ({"checkpoint_every": -2}, "checkpoint_every"),
    ],
)
def test_bad_arguments(kwargs: dict, field: str) -> None:
    _, env, _, loss = _setup(LOSSES["ntd_gradient"])
    args = {"steps": 3, "lr": LR, **kwargs}
    with pytest.raises(ValueError, match=rf"^{field}: "):
        run_online(env, loss, **args)


def test_refuses_a_loss_or_env_without_the_tensor_face() -> None:
    _, env, _, loss = _setup(LOSSES["ntd_gradient"])
    with pytest.raises(ValueError, match=r"^loss: "):
        run_online(env, torch.nn.Linear(2, 2), steps=1, lr=LR)
    with pytest.raises(ValueError, match=r"^env: "):
        run_online(object(), loss, steps=1, lr=LR)


def test_num_threads_is_set_for_the_run_and_restored_after() -> None:
    """``num_threads`` holds during the run (the step hook sees it) and the previous setting is
    back after a run, after a refused call and after a run whose hook raised; ``None`` leaves
    the setting alone; a bad value is refused naming the field."""
    _, env, _, loss = _setup(LOSSES["ntd_gradient"])
    before = torch.get_num_threads()
    seen: list[int] = []

    def hook(tr):
        seen.append(torch.get_num_threads())

    try:
        torch.set_num_threads(2)
        run_online(env, loss, steps=2, lr=LR, step_hook=hook, num_threads=1)
        assert seen == [1, 1] and torch.get_num_threads() == 2
        run_online(env, loss, steps=1, lr=LR, step_hook=hook, num_threads=None)
        assert seen[-1] == 2
        with pytest.raises(ValueError, match=r"^steps: "):
            run_online(env, loss, steps=-1, lr=LR, num_threads=1)
        assert torch.get_num_threads() == 2

        def fail(tr):
            raise RuntimeError("hook failed")

        with pytest.raises(RuntimeError, match="hook failed"):
            run_online(env, loss, steps=1, lr=LR, step_hook=fail, num_threads=1)
        assert torch.get_num_threads() == 2
        for bad in (0, 1.5, True):
            with pytest.raises(ValueError, match=r"^num_threads: "):
                run_online(env, loss, steps=1, lr=LR, num_threads=bad)
    finally:
        torch.set_num_threads(before)


def _pendulum(seed: int = 0):
    from torchrl_nsg.envs import PendulumSwingUpEnv
    from torchrl_nsg.modules import GaussianMLPPolicy, NormalizedRBF, TDLambdaValueCritic

    env = PendulumSwingUpEnv(batch_size=[2], seed=seed + 1, episode_seconds=0.6)  # 30 steps
    policy = GaussianMLPPolicy(
        3, 4, population_shape=(2,), generator=torch.Generator().manual_seed(seed)
    )
    rbf = NormalizedRBF((5, 4))
    critic = TDLambdaValueCritic(
        rbf.n_features,
        alpha_v=0.1,
        gamma=0.95,
        lam=0.5,
        population_shape=(2,),
        feature_map=rbf.from_observation,
    )
    loss = NTDLoss(policy, critic, gamma=0.95, lam_w=0.5, alpha_w=0.01, normalize_step=True)
    return env, policy, loss


def test_pendulum_runner_equals_collector_and_resumes(tmp_path) -> None:
    """The pendulum (episodes of 30 steps: traces reset at each truncation, the env reset by
    the runner) through run_online equals Collector + NTDLoss + SGD, and a run stopped at step
    45 (mid-episode) and resumed equals the uninterrupted one bit for bit."""
    steps = 90
    env, policy, loss = _pendulum()
    collector = Collector(
        env,
        policy,
        frames_per_batch=2,
        total_frames=2 * steps,
        auto_register_policy_transforms=False,
    )
    torch.manual_seed(7)
    opt = torch.optim.SGD(policy.parameters(), lr=LR)
    try:
        train_online(loss, opt, steps=steps, data=collector, record=())
    finally:
        collector.shutdown()
    env2, policy2, loss2 = _pendulum()
    torch.manual_seed(7)
    run_online(env2, loss2, steps=steps, lr=LR)
    assert (policy2.theta - _pendulum()[1].theta).abs().max() > 1e-6
    torch.testing.assert_close(policy2.theta, policy.theta, rtol=0, atol=1e-10)

    ckpt = tmp_path / "p.pt"
    env3, _, loss3 = _pendulum()
    torch.manual_seed(7)
    run_online(env3, loss3, steps=45, lr=LR, checkpoint_path=ckpt, checkpoint_every=15)
    torch.manual_seed(0)
    env4, policy4, loss4 = _pendulum()
    run_online(env4, loss4, steps=steps, lr=LR, checkpoint_path=ckpt)
    torch.testing.assert_close(policy4.theta, policy2.theta, rtol=0, atol=0)
