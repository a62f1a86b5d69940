"""The stability options beyond the thesis: ``max_gain`` (bounded LMS gain) and
``max_fisher_norm`` (Fisher-length actor step); docs/design.md, *Stability options*.

* Off by default, the thesis's recursions bit for bit: short runs of every loss on both faces
  (the per-step runner and the TorchRL face) hash to the digests the package produced before
  the options existed (``_GOLDEN``, computed with commit 01d17ba by ``python
  tests/test_stability.py``, which prints the digests of the installed package).
* A stream with one huge score: the uncapped ŵ recursion overshoots by the gain − 1 times the
  residual, the capped one (``max_gain=1``) lands exactly on the sample.
* The Fisher-length step bounds the exact KL divergence of one policy step on a finite MDP.
"""

from __future__ import annotations

import hashlib
import math

import pytest
import torch

from torchrl_nsg.envs import FiniteMDPEnv, PendulumSwingUpEnv, random_mdp
from torchrl_nsg.exact import policy_chain, stationary_distribution
from torchrl_nsg.modules import (
    GaussianMLPPolicy,
    NormalizedRBF,
    SigmoidPolicy,
    TDLambdaValueCritic,
)
from torchrl_nsg.objectives import (
    ExtendedNTDLoss,
    GPOMDPLoss,
    KimuraACLoss,
    KondaActorCriticLoss,
    LSLSDPGLoss,
    NACLoss,
    NSGLoss,
    NTDLoss,
)
from torchrl_nsg.objectives.common import Transition
from torchrl_nsg.training import run_online

S, N = 5, 3

FINITE = {
    "ntd": lambda p, **kw: NTDLoss(p, gamma=0.9, lam_w=0.5, beta=0.999, alpha_w=0.2, **kw),
    "ntd_normalized": lambda p, **kw: NTDLoss(p, gamma=0.9, alpha_w=0.2, normalize_step=True, **kw),
    "ntd_ls": lambda p, **kw: NTDLoss(p, gamma=0.9, estimator="least_squares", **kw),
    "extended_ntd": lambda p, **kw: ExtendedNTDLoss(p, gamma=0.9, alpha_w=0.2, alpha_b=0.05, **kw),
    "nac": lambda p, **kw: NACLoss(p, gamma=0.9, update_every=5, **kw),
    "kimura_ac": lambda p, **kw: KimuraACLoss(p, gamma=0.9, lam=0.5, alpha_v=0.2, **kw),
    "gpomdp": lambda p, **kw: GPOMDPLoss(p, gamma=0.9, baseline="value", **kw),
    "konda_ac": lambda p, **kw: KondaActorCriticLoss(p, gamma=0.9, **kw),
    "lslsd_b_star": lambda p, **kw: LSLSDPGLoss(p, baseline="b_star", beta=0.99, **kw),
    "nsg": lambda p, **kw: NSGLoss(p, **kw),
    "nsg_gradient": lambda p, **kw: NSGLoss(
        p, estimator="gradient", alpha_w=0.1, beta=0.999, mean_forgetting=0.99, **kw
    ),
}


def _finite(make, steps: int, face: str, **options) -> torch.Tensor:
    """θ after ``steps`` transitions of one loss on 3 random 5-state MDPs (seeded), either by
    the per-step runner or by the TorchRL face (slices of 4 steps, ``loss_actor`` + SGD)."""
    mdp = random_mdp(S, batch_shape=(N,), generator=torch.Generator().manual_seed(0))
    env = FiniteMDPEnv.from_mdp(mdp, seed=1)
    policy = SigmoidPolicy(S, population_shape=(N,), theta0=mdp.theta0)
    loss = make(policy, **options)
    if face == "runner":
        out = run_online(
            env,
            loss,
            steps=steps,
            lr=0.1,
            record={"theta": lambda: policy.theta},
            generator=torch.Generator().manual_seed(2),
        )
        return out["theta"]
    torch.manual_seed(2)
    opt = torch.optim.SGD(policy.parameters(), lr=0.1)
    thetas = []
    td = env.reset()
    for _ in range(steps // 4):
        roll = env.rollout(4, policy, tensordict=td, auto_reset=False, break_when_any_done=False)
        td = roll[..., -1]["next"].clone()
        out = loss(roll)
        opt.zero_grad()
        out["loss_actor"].backward()
        opt.step()
        thetas.append(policy.theta.detach().clone())
    return torch.stack(thetas)


def _pendulum(algo: str, steps: int, **options) -> torch.Tensor:
    """θ of 3 pendulum learners (the swing-up figures' NTD / extended NTD*) after ``steps``."""
    env = PendulumSwingUpEnv(batch_size=[N], seed=1, episode_seconds=steps * 0.02)
    policy = GaussianMLPPolicy(
        3, 4, population_shape=(N,), generator=torch.Generator().manual_seed(0)
    )
    rbf = NormalizedRBF((5, 5))
    critic_options = {k: v for k, v in options.items() if k == "max_gain"}
    critic = TDLambdaValueCritic(
        rbf.n_features,
        alpha_v=0.5,
        gamma=0.98,
        lam=0.9,
        population_shape=(N,),
        feature_map=rbf.from_observation,
        **critic_options,
    )
    kwargs = dict(gamma=0.98, alpha_w=0.05, normalize_step=True, beta=0.9999, **options)
    if algo == "ntd":
        loss = NTDLoss(policy, critic, **kwargs)
    else:
        loss = ExtendedNTDLoss(policy, critic, alpha_b=0.05, b2="analytic", **kwargs)
    torch.manual_seed(3)
    out = run_online(env, loss, steps=steps, lr=0.05, record={"theta": lambda: policy.theta})
    return out["theta"]


def _digest(x: torch.Tensor) -> str:
    return hashlib.sha256(x.detach().double().contiguous().numpy().tobytes()).hexdigest()[:16]


def _all_digests() -> dict[str, str]:
    out = {}
    for name, make in FINITE.items():
        for face in ("runner", "torchrl"):
            out[f"{name}/{face}"] = _digest(_finite(make, 40, face))
    for algo in ("ntd", "extended_ntd_star"):
        out[f"pendulum_{algo}"] = _digest(_pendulum(algo, 60))
    return out


#: digests of the runs above, produced by the package before the stability options existed.
_GOLDEN: dict[str, str] = {
    "ntd/runner": "ffa01a4bb69ca472",
    "ntd/torchrl": "1bc4b9e798408159",
    "ntd_normalized/runner": "ec553aa93f4c212a",
    "ntd_normalized/torchrl": "2ba52a4d14cfa927",
    "ntd_ls/runner": "4b9dec926674104a",
    "ntd_ls/torchrl": "08b8c76e8c5e53b1",
    "extended_ntd/runner": "8f227c1d222c6d95",
    "extended_ntd/torchrl": "6cb8ccd01451e464",
    "nac/runner": "6fe9c85b0fc558d6",
    "nac/torchrl": "60173991485cb449",
    "kimura_ac/runner": "008856342537dd5a",
    "kimura_ac/torchrl": "9dad2835334de849",
    "gpomdp/runner": "fa3119b62c75ecef",
    "gpomdp/torchrl": "dd524e5e3691f155",
    "konda_ac/runner": "e9994e553a8c26f3",
    "konda_ac/torchrl": "e9222db95afdd228",
    "lslsd_b_star/runner": "b6adec6d73b13895",
    "lslsd_b_star/torchrl": "b442a9e6a64559ec",
    "nsg/runner": "d78ff036af6facb2",
    "nsg/torchrl": "c451883cc8e43df4",
    # produced by the package before NSG's "gradient" estimator had max_gain
    "nsg_gradient/runner": "5fe1fa99519bdb45",
    "nsg_gradient/torchrl": "8a891d72c0d23b64",
    "pendulum_ntd": "ae0323c6f0933964",
    "pendulum_extended_ntd_star": "86136c2ac5315a19",
}


#: the option-on runs pinned (``_GOLDEN_ON``): the losses with an LMS recursion under a gain
#: bound that binds here (0.5), every score-based loss under a Fisher length that binds
#: (0.05), and both together on NTD; the pendulum learners under the bound.
_ON = {
    "max_gain": ("ntd", "ntd_normalized", "extended_ntd", "kimura_ac", "nsg_gradient"),
    "max_fisher_norm": ("ntd", "extended_ntd", "kimura_ac", "gpomdp", "lslsd_b_star", "nsg"),
}
_ON_VALUES = {"max_gain": 0.5, "max_fisher_norm": 0.05}


def _on_runs() -> dict[str, tuple]:
    """key -> (loss name or ``pendulum_<algo>``, face, options) of every pinned option-on run."""
    runs = {}
    for option, names in _ON.items():
        for name in names:
            for face in ("runner", "torchrl"):
                runs[f"{name}/{face}/{option}"] = (name, face, {option: _ON_VALUES[option]})
    for face in ("runner", "torchrl"):
        runs[f"ntd/{face}/both"] = ("ntd", face, dict(_ON_VALUES))
    for algo in ("ntd", "extended_ntd_star"):
        runs[f"pendulum_{algo}/max_gain"] = (f"pendulum_{algo}", None, {"max_gain": 1.0})
    return runs


def _on_digest(name: str, face: str | None, options: dict) -> str:
    if name.startswith("pendulum_"):
        return _digest(_pendulum(name.removeprefix("pendulum_"), 60, **options))
    return _digest(_finite(FINITE[name], 40, face, **options))


#: digests of the option-on runs, produced by commit 1543335 (before the options' per-step
#: cost was cut; ``python tests/test_stability.py --on`` prints those of the installed package):
#: the cheaper steps compute the same numbers.
_GOLDEN_ON: dict[str, str] = {
    "ntd/runner/max_gain": "f1506934647978f5",
    "ntd/torchrl/max_gain": "f8d6baa34c078f4f",
    "ntd_normalized/runner/max_gain": "701cca0eb66c1be5",
    "ntd_normalized/torchrl/max_gain": "946cc9e9c80325fe",
    "extended_ntd/runner/max_gain": "5462f108659d8505",
    "extended_ntd/torchrl/max_gain": "09cc2c637e881b6d",
    "kimura_ac/runner/max_gain": "4c20e19868a37164",
    "kimura_ac/torchrl/max_gain": "8ce8af5db1bfa6cd",
    "nsg_gradient/runner/max_gain": "05ec33e6a7241e1b",
    "nsg_gradient/torchrl/max_gain": "229b80821a930cc1",
    "ntd/runner/max_fisher_norm": "5358b34981e43792",
    "ntd/torchrl/max_fisher_norm": "5d209a7f68f55bb7",
    "extended_ntd/runner/max_fisher_norm": "2f2de6a54fef2308",
    "extended_ntd/torchrl/max_fisher_norm": "3c48fbc4a2158c1c",
    "kimura_ac/runner/max_fisher_norm": "99e07deb8a09d5e8",
    "kimura_ac/torchrl/max_fisher_norm": "76d7a50f704a8c5c",
    "gpomdp/runner/max_fisher_norm": "0748b679dbab86b3",
    "gpomdp/torchrl/max_fisher_norm": "8e7c56663223a0c9",
    "lslsd_b_star/runner/max_fisher_norm": "06faaa55df8f29e0",
    "lslsd_b_star/torchrl/max_fisher_norm": "61a70a08893ec6c1",
    "nsg/runner/max_fisher_norm": "7a3c7539545aa9fe",
    "nsg/torchrl/max_fisher_norm": "79f1b0806a4e382a",
    "ntd/runner/both": "8b2bfe70dd9e9a48",
    "ntd/torchrl/both": "c60115806697e285",
    "pendulum_ntd/max_gain": "1a1b11164ffc06c7",
    "pendulum_extended_ntd_star/max_gain": "33ce3c23f5a95f4d",
}


@pytest.mark.parametrize("key", sorted(_GOLDEN_ON))
def test_options_on_are_pinned_bit_for_bit(key: str) -> None:
    assert _on_digest(*_on_runs()[key]) == _GOLDEN_ON[key]


def test_option_on_runs_are_all_pinned_and_bound() -> None:
    """Every option-on run is pinned, and its option changes the run (it binds: the pin is not
    the option-off run's)."""
    assert sorted(_GOLDEN_ON) == sorted(_on_runs())
    for key, (name, face, _) in _on_runs().items():
        off = f"{name}/{face}" if face else name
        assert _GOLDEN_ON[key] != _GOLDEN[off], key


@pytest.mark.parametrize("key", sorted(_GOLDEN))
def test_options_off_are_the_thesis_recursions_bit_for_bit(key: str) -> None:
    name, _, face = key.partition("/")
    if name.startswith("pendulum_"):
        got = _pendulum(name.removeprefix("pendulum_"), 60)
    else:
        got = _finite(FINITE[name], 40, face)
    assert _digest(got) == _GOLDEN[key]


# ----- max_gain: a stream with one huge score ------------------------------------------------
def _huge_score_stream(max_gain):
    """One learner's NTD (λ_w = 0, α_w = 0.1) fed 40 ordinary transitions of a 2-feature chain
    (ψ ~ N(0, 0.25 I)) and then one with ψ = (30, 40), ‖ψ‖² = 2500: the gain of that step is
    α_w‖ψ‖² = 250. Returns (the loss, ŵ before that step, δ_w of that step, ψ)."""
    g = torch.Generator().manual_seed(0)
    policy = SigmoidPolicy(2, theta0=torch.zeros(2, dtype=torch.float64))
    loss = NTDLoss(policy, gamma=0.9, alpha_w=0.1, alpha_v=0.1, max_gain=max_gain)
    loss.prepare(torch.Size([]))
    one_hot = torch.eye(2, dtype=torch.float64)

    def transition(t: int, psi: torch.Tensor) -> Transition:
        s, s2 = one_hot[t % 2], one_hot[(t + 1) % 2]
        r = torch.tensor(1.0 + (t % 3), dtype=torch.float64)
        return Transition(s, torch.tensor(0), r, s2, psi)

    for t in range(40):
        loss.step(transition(t, 0.5 * torch.randn(2, generator=g, dtype=torch.float64)))
    w_before = loss.w.clone()
    psi = torch.tensor([30.0, 40.0], dtype=torch.float64)
    tr = transition(40, psi)
    # δ_w of the step: δ_v (the critic's TD error with its v before the step) − ψᵀŵ
    delta_v = tr.reward + 0.9 * loss.value_critic.value(tr.next_observation)
    delta_v = delta_v - loss.value_critic.value(tr.observation)
    delta_w = delta_v - psi @ w_before
    loss.step(tr)
    return loss, w_before, delta_w, psi


def test_huge_score_uncapped_overshoots_and_capped_lands_on_the_sample() -> None:
    loss, w0, delta_w, psi = _huge_score_stream(None)
    # the thesis's step: the residual on the sample becomes (1 − 250)·δ_w
    residual = (delta_w + psi @ w0) - psi @ loss.w
    assert abs(residual / delta_w + 249.0) < 1e-9
    assert loss.w.norm() > 100 * w0.norm()
    capped, w0c, delta_wc, _ = _huge_score_stream(1.0)
    # the 40 ordinary steps had gains below 1: nothing capped (equal to rounding: the capped
    # path multiplies by its step instead of fusing it into the add)
    torch.testing.assert_close(w0c, w0, rtol=1e-12, atol=0.0)
    # max_gain = 1: the step zeroes the residual exactly and moves ŵ by δ_w/‖ψ‖ at most
    residual = (delta_wc + psi @ w0c) - psi @ capped.w
    assert abs(residual) < 1e-9 * abs(delta_wc)
    assert (capped.w - w0c).norm() <= abs(delta_wc) / psi.norm() * (1 + 1e-12)
    out = capped._stability_outputs()
    assert out["gain"].item() == pytest.approx(250.0, rel=1e-12)
    assert out["gain_peak"].item() == pytest.approx(250.0, rel=1e-12)
    assert out["capped_share"].item() == pytest.approx(1 / 41, rel=1e-12)


def test_max_gain_inf_records_gains_and_changes_nothing() -> None:
    make = FINITE["ntd"]
    base = _finite(make, 40, "runner")
    inf = _finite(make, 40, "runner", max_gain=math.inf)
    torch.testing.assert_close(inf, base, rtol=1e-12, atol=1e-14)
    mdp = random_mdp(S, batch_shape=(N,), generator=torch.Generator().manual_seed(0))
    policy = SigmoidPolicy(S, population_shape=(N,), theta0=mdp.theta0)
    loss = make(policy, max_gain=math.inf)
    torch.manual_seed(0)
    out = loss(FiniteMDPEnv.from_mdp(mdp, seed=1).rollout(20, policy))
    assert set(out.keys()) >= {"gain", "gain_peak", "capped_share", "critic_gain_peak"}
    assert (out["gain_peak"] > 0).all() and (out["gain_peak"] >= out["gain"]).all()
    assert (out["capped_share"] == 0).all()
    assert list(out.keys()) == loss.out_keys


def test_max_gain_per_learner_is_contained() -> None:
    """Learner 0 uncapped (inf), learners 1, 2 capped hard: learner 0's θ is the uncapped run's
    to rounding, the others move differently."""
    make = FINITE["extended_ntd"]
    base = _finite(make, 40, "runner")
    mixed = _finite(make, 40, "runner", max_gain=torch.tensor([math.inf, 0.05, 0.01]))
    torch.testing.assert_close(mixed[..., 0, :], base[..., 0, :], rtol=1e-12, atol=1e-14)
    for i in (1, 2):
        assert (mixed[-1, i] - base[-1, i]).abs().max() > 1e-6


def test_max_gain_keeps_nsg_gradient_estimator_finite() -> None:
    """NSG's inversion-free w recursion is an LMS filter on φ_ι = ψ + √ι L̂(s): at α_w = 3
    (no normalisation) its per-step gain α_w‖φ_ι‖² reaches 23–58 on 3 random 5-state MDPs and ŵ
    overflows within 200 steps (θ held fixed, lr = 0); max_gain = 1 keeps ‖ŵ‖ of order one and
    records the same uncapped gains; ``math.inf`` records them and changes nothing; the least
    squares estimator refuses the option (it has no gain to bound)."""
    mdp = random_mdp(S, batch_shape=(N,), generator=torch.Generator().manual_seed(0))

    def run(max_gain):
        env = FiniteMDPEnv.from_mdp(mdp, seed=1)
        policy = SigmoidPolicy(S, population_shape=(N,), theta0=mdp.theta0)
        loss = NSGLoss(policy, estimator="gradient", alpha_w=3.0, beta=0.999,
                       mean_forgetting=0.99, max_gain=max_gain)  # fmt: skip
        run_online(env, loss, steps=200, lr=0.0, generator=torch.Generator().manual_seed(2))
        return loss.w.clone(), loss._stability_outputs()

    w_free, _ = run(None)
    w_inf, out_inf = run(math.inf)
    w_cap, out_cap = run(1.0)
    assert (w_free.norm(dim=-1) > 1e10).all()
    torch.testing.assert_close(w_inf, w_free, rtol=1e-9, atol=0.0)
    assert (out_inf["capped_share"] == 0).all()
    assert (w_cap.norm(dim=-1) < 10).all()
    assert (out_cap["gain_peak"] > 20).all() and (out_cap["capped_share"] > 0).all()
    torch.testing.assert_close(out_cap["gain_peak"], out_inf["gain_peak"], rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"^max_gain: "):
        NSGLoss(SigmoidPolicy(S, population_shape=(N,)), max_gain=1.0)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"max_gain": 0.0}, "max_gain"),
        ({"max_gain": -1.0}, "max_gain"),
        ({"max_gain": "big"}, "max_gain"),
        ({"max_gain": True}, "max_gain"),
        ({"max_gain": [1.0, 2.0]}, "max_gain"),
        ({"max_fisher_norm": 0.0}, "max_fisher_norm"),
        ({"max_fisher_norm": math.inf}, "max_fisher_norm"),
        ({"max_fisher_norm": 0.1, "fisher_forgetting": 1.0}, "fisher_forgetting"),
    ],
)
def test_bad_stability_options_are_refused_naming_the_field(kwargs, field) -> None:
    policy = SigmoidPolicy(S, population_shape=(N,))
    with pytest.raises(ValueError, match=f"^{field}"):
        NTDLoss(policy, gamma=0.9, **kwargs)


def test_options_on_checkpoint_and_resume_bit_for_bit(tmp_path) -> None:
    def run(steps: int, **kw) -> torch.Tensor:
        mdp = random_mdp(S, batch_shape=(N,), generator=torch.Generator().manual_seed(0))
        env = FiniteMDPEnv.from_mdp(mdp, seed=1)
        policy = SigmoidPolicy(S, population_shape=(N,), theta0=mdp.theta0)
        loss = ExtendedNTDLoss(
            policy, gamma=0.9, alpha_w=0.2, alpha_b=0.05, max_gain=0.5, max_fisher_norm=0.05
        )
        gen = torch.Generator().manual_seed(2)
        run_online(env, loss, steps=steps, lr=0.1, generator=gen, **kw)
        return torch.cat([policy.theta.detach(), loss.fisher_sum.unsqueeze(-1)], -1)

    whole = run(60)
    ckpt = tmp_path / "run.pt"
    run(60, checkpoint_path=ckpt, checkpoint_every=25)
    state = torch.load(ckpt, weights_only=False)
    assert "gain_monitor.peak" in state["loss"] and "fisher_sum" in state["loss"]
    ckpt.unlink()
    run(25, checkpoint_path=ckpt)  # stopped after 25 steps ...
    resumed = run(60, checkpoint_path=ckpt)  # ... and resumed
    assert torch.equal(resumed, whole)


# ----- max_fisher_norm: the KL of one step, exactly ---------------------------------------------
def _step_kls(max_fisher_norm, steps: int = 1500, lr: float = 0.1):
    """Exact KL divergence E_{s~d_θt} KL(π_θt(·|s) ‖ π_θt+1(·|s)) of every step ``[steps, N]``
    of NTD (λ_w = 0.5, α_w = 0.2) on 3 random 5-state MDPs from θ = 0, and the Fisher scales."""
    mdp = random_mdp(S, batch_shape=(N,), generator=torch.Generator().manual_seed(0))
    env = FiniteMDPEnv.from_mdp(mdp, seed=1)
    policy = SigmoidPolicy(S, population_shape=(N,))
    loss = NTDLoss(policy, gamma=0.9, lam_w=0.5, alpha_w=0.2, max_fisher_norm=max_fisher_norm)
    scale = (lambda: loss.fisher_scale) if max_fisher_norm else (lambda: torch.ones(N))
    out = run_online(
        env,
        loss,
        steps=steps,
        lr=lr,
        record={"theta": lambda: policy.theta, "scale": scale},
        generator=torch.Generator().manual_seed(2),
    )
    th = out["theta"]  # [steps + 1, N, d]
    K = th.shape[0]
    tables = SigmoidPolicy(S, population_shape=(K * N,), theta0=th.reshape(K * N, -1))
    feats = mdp.features.expand(K, *mdp.features.shape).reshape(K * N, S, -1)
    pi = tables.table(feats)[0].detach().reshape(K, N, S, 2)
    d = stationary_distribution(policy_chain(mdp.P.expand(K, *mdp.P.shape), pi))
    xlogy = torch.special.xlogy
    kl = (xlogy(pi[:-1], pi[:-1]) - xlogy(pi[:-1], pi[1:])).sum(-1)
    return (d[:-1] * kl).sum(-1), out["scale"][1:]


def test_fisher_length_step_bounds_the_exact_kl_of_each_step() -> None:
    """With c = 0.02, α = 0.1 the bound α²c²/2 binds at every step after the first few; the
    exact KL of a step stays within it up to the estimate's error: at most 2× the bound over
    the 3 × 1300 steps after a warm-up of 200, at most 1.5× at the 99th percentile, and about
    a third of it on average (measured: 1.62, 1.31 and 0.37; ‖d‖_F̂ is a running mean over
    ~1000 transitions of a heavy-tailed quotient, and KL ≈ ½ΔθᵀF̄_aΔθ holds to second order).
    Without the option the same run's early steps exceed the bound by orders of magnitude."""
    c, lr, warm = 0.02, 0.1, 200
    bound = lr**2 * c**2 / 2
    kl, scale = _step_kls(c, lr=lr)
    ratio = kl[warm:] / bound
    assert (scale[warm:] < 1).double().mean() > 0.99  # the bound is what moves θ
    assert ratio.max() < 2.0
    assert ratio.quantile(0.99) < 1.5
    assert 0.2 < ratio.mean() < 0.6
    free, _ = _step_kls(None, lr=lr)
    assert (free / bound).amax() > 1e3  # (then it saturates: the later steps barely move π)


# ----- max_gain on a deep policy: the collapse guard ---------------------------------------------
def _cartpole_ntd(max_gain: float, frames: int = 1024):
    """NTD on a 2×16 tanh MLP actor (through the any-actor adapter) on CartPole-v1 for
    ``frames`` frames in slices of 16 (the default TD(0) critic on the raw observation), then one
    constructed slice: a collected slice with its observations scaled by 10, so that the
    critic's gain α_v‖φ‖² grows 100-fold, its TD errors explode and with them ŵ. Returns
    (‖ŵ‖ before that slice, the loss's outputs after it)."""
    from tensordict.nn import TensorDictModule
    from torch import nn
    from torchrl.collectors import Collector
    from torchrl.envs import GymEnv
    from torchrl.modules import ProbabilisticActor

    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(4, 16), nn.Tanh(), nn.Linear(16, 2))
    actor = ProbabilisticActor(
        TensorDictModule(net, ["observation"], ["logits"]),
        in_keys=["logits"],
        distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
    )
    env = GymEnv("CartPole-v1", categorical_action_encoding=True)
    env.set_seed(0)
    loss = NTDLoss(actor, gamma=0.99, alpha_w=0.05, normalize_step=True, max_gain=max_gain)
    opt = torch.optim.SGD(actor.parameters(), lr=0.003)
    collector = Collector(
        env, actor, frames_per_batch=16, total_frames=frames, auto_register_policy_transforms=False
    )
    try:
        for batch in collector:
            out = loss(batch)
            opt.zero_grad()
            out["loss_actor"].backward()
            opt.step()
    finally:
        collector.shutdown()
    before = loss.w.norm().item()
    huge = batch.clone()
    huge["observation"] = huge["observation"] * 10.0
    huge["next", "observation"] = huge["next", "observation"] * 10.0
    loss.reset_gain_diagnostics()
    return before, loss(huge)


def test_bounded_gain_keeps_ntd_finite_on_a_deep_policy() -> None:
    """The unbounded recursions (``max_gain=inf``: the thesis's steps, gains recorded) are
    driven past their bound by the constructed slice (the critic's gain reaches 33: measured)
    and ‖ŵ‖ jumps from 1.4 to 2e6 (the deep-gym collapse, in one slice); with ``max_gain=1`` the
    critic's steps of that slice are capped and ‖ŵ‖ stays within 100× (measured: 23)."""
    before, free = _cartpole_ntd(math.inf)
    assert math.isfinite(before) and 0 < before < 1e2
    assert free["critic_gain_peak"].item() > 10.0 and free["critic_capped_share"].item() == 0
    assert not (free["npg_norm"].item() < 1e4 * before)  # an overflow (inf/NaN) counts too
    before_c, capped = _cartpole_ntd(1.0)
    assert capped["critic_capped_share"].item() > 0.5
    assert math.isfinite(capped["npg_norm"].item())
    assert capped["npg_norm"].item() < 100 * before_c


if __name__ == "__main__":  # print the digests of the installed package (see the docstring)
    import sys

    if "--on" in sys.argv:
        for k, run in _on_runs().items():
            print(f'    "{k}": "{_on_digest(*run)}",')
    else:
        for k, v in _all_digests().items():
            print(f'    "{k}": "{v}",')
