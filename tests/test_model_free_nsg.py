"""Model-free NSG vs model-free Kakade NPG on random MDPs (tiny configurations)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from math import inf
from pathlib import Path

import pytest
import torch
from test_nsg import make_case, onehot_loss, rollout

from torchrl_nsg.envs import FiniteMDPEnv
from torchrl_nsg.envs.generators import FiniteMDP
from torchrl_nsg.exact import analyze, average_reward, differential_action_values
from torchrl_nsg.experiments.model_free_nsg import (
    ModelFreeNSGConfig,
    choose_alphas,
    exact_population,
    make_loss,
    make_mdps,
    run,
    run_population,
    sweep_population,
)
from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.modules.lsd_critic import LSDCritic
from torchrl_nsg.objectives import ExactLSD, LogitBox, NSGLoss, SplitHalfIota
from torchrl_nsg.objectives.exact_lsd import lsd_relative_error
from torchrl_nsg.training import run_online

ROOT = Path(__file__).resolve().parents[1]

TINY = dict(
    n_states=[3],
    n_mdps=16,
    steps=300,
    pre_steps=100,
    n_records=4,
    algorithms=["nsg", "kakade_ntd"],
    plot=False,
)


def test_tiny_run_learns_and_writes_outputs(tmp_path):
    """16 three-state MDPs, 300 per-step updates on run_online after 100 pre-learning steps:
    both learners raise the mean exact R(θ) (observed 0.39 → 0.94 (NSG) and 0.39 → 0.91 (NTD);
    asked: +0.2, while the standard error of a mean over 16 learners is ~0.26/√16 ≈ 0.07), and
    the files hold one row per (size, algorithm, record)."""
    summary = run(ModelFreeNSGConfig(**TINY), tmp_path)
    print(json.dumps(summary["final_mean_R"]), summary["initial_mean_R"])
    r0 = summary["initial_mean_R"]["3"]
    for name in ("nsg", "kakade_ntd"):
        assert summary["final_mean_R"]["3"][name] > r0 + 0.2, summary
        assert 0.0 <= summary["success_rate"]["3"][name] <= 1.0
        assert summary["n_diverged"]["3"][name] == 0
        assert summary["wall_time_s"]["3"][name] > 0
    with open(tmp_path / "model_free_nsg.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 * (300 // 75 + 1)  # 300 updates recorded every 75, plus the final
    assert sorted({int(r["step"]) for r in rows}) == [0, 75, 150, 225, 300]
    assert {r["algorithm"] for r in rows} == {"nsg", "kakade_ntd"}
    assert json.loads((tmp_path / "summary.json").read_text())["steps"] == 300


def test_common_random_numbers_and_losses():
    cfg = ModelFreeNSGConfig(**TINY)
    a, b = make_mdps(3, cfg), make_mdps(3, cfg)
    assert torch.equal(a.P, b.P) and torch.equal(a.theta0, b.theta0)
    assert a.P.shape == (16, 3, 2, 3)
    policy = SigmoidPolicy(3, population_shape=(16,), theta0=a.theta0)
    assert make_loss("nsg", policy, cfg).iota == 1.0
    assert make_loss("kakade_lsd", policy, cfg).iota == 0.0
    assert make_loss("kakade_ntd", policy, cfg).estimator == "least_squares"


def test_slices_keep_the_torchrl_path():
    """``slice_len = 5`` runs Collector-style slices through train_online (one update per
    slice, the policy held fixed within it): 40 env steps are 8 updates, recorded every 2
    (steps counted in env steps), pre-learning ceil(12/5) = 3 slices."""
    cfg = ModelFreeNSGConfig(**{**TINY, "steps": 40, "pre_steps": 12, "slice_len": 5})
    res = run_population("nsg", 3, cfg, make_mdps(3, cfg), seed=3)
    assert res["step"].tolist() == [0, 10, 20, 30, 40]
    assert torch.isfinite(res["average_reward"]).all() and not res["diverged"].any()


def test_runner_path_caps_every_step():
    """On the per-step runner the safeguards act after every update (``on_step``): with a tight
    logit box (0.5) most learners are clipped on (nearly) all of their 30 updates (observed up
    to 30, median 29), more often than the 30 / 5 = 6 updates of ``slice_len = 5`` allow."""
    cfg = ModelFreeNSGConfig(**{**TINY, "steps": 30, "pre_steps": 10, "max_logit": 0.5})
    res = run_population("nsg", 3, cfg, make_mdps(3, cfg), seed=3)
    assert res["step"].tolist()[-1] == 30
    assert res["clipped"].max() == 30 and (res["clipped"] > 6).sum() >= 8
    assert torch.isfinite(res["average_reward"]).all()


def test_step_cap_and_logit_clip():
    """After ``after_step``: ‖Δθ‖ ≤ max_step per learner and |Φθ| ≤ max_logit."""
    cfg = ModelFreeNSGConfig(**TINY, max_step=0.5, max_logit=2.0)
    mdp = make_mdps(3, cfg)
    policy = SigmoidPolicy(3, population_shape=(16,), theta0=mdp.theta0)
    box = LogitBox(mdp.features, cfg.max_step, cfg.max_logit)
    before = policy.theta.detach().clone()
    with torch.no_grad():
        policy.theta.add_(torch.randn(16, 3, generator=torch.Generator().manual_seed(0)) * 5)
        box.apply(policy.theta, before)
    theta = policy.theta.detach()
    logits = (mdp.features @ theta.unsqueeze(-1)).squeeze(-1)
    assert (logits.abs() <= 2.0 + 1e-9).all()
    unclipped = box.clipped == 0
    assert ((theta - before).norm(dim=-1)[unclipped] <= 0.5 + 1e-12).all()


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"n_states": [1]}, "n_states"),
        ({"n_states": []}, "n_states"),
        ({"n_mdps": 0}, "n_mdps"),
        ({"steps": 0}, "steps"),
        ({"pre_steps": -1}, "pre_steps"),
        ({"algorithms": ["nac"]}, "algorithms"),
        ({"alphas": {"nsg": -1.0, "kakade_ntd": 0.1, "kakade_lsd": 0.1}}, "alphas.nsg"),
        ({"alphas": {"nsg": 0.1}}, "alphas"),
        ({"beta": 0.0}, "beta"),
        ({"gamma": 1.0}, "gamma"),
        ({"max_step": 0.0}, "max_step"),
        ({"max_logit": 0.0}, "max_logit"),
        ({"success_threshold": 1.5}, "success_threshold"),
    ],
)
def test_bad_config(kwargs, field):
    with pytest.raises(ValueError, match=f"^{field}"):
        ModelFreeNSGConfig(**kwargs)


def test_entry_point_writes_figure(tmp_path):
    cmd = [
        sys.executable,
        str(ROOT / "trainers" / "model_free_nsg.py"),
        f"hydra.run.dir={tmp_path}",
        "n_states=[3]",
        "n_mdps=4",
        "steps=40",  # 40 per-step updates (the runner's default slice_len = 1)
        "pre_steps=10",
        "n_records=2",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "model_free_nsg.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "summary.json").read_text())["n_mdps"] == 4
    bad = subprocess.run([*cmd, "beta=2.0"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "beta" in bad.stderr


# ----- α sweep ---------------------------------------------------------------------------------
def test_choose_alphas_rule():
    """Largest success, then fewest median steps to success, then the smaller α; per size."""
    rows = [
        dict(n_states=3, algorithm="nsg", alpha=0.1, success_rate=0.5, steps_to_success_median=90),
        dict(n_states=3, algorithm="nsg", alpha=0.3, success_rate=0.7, steps_to_success_median=80),
        dict(n_states=3, algorithm="nsg", alpha=1.0, success_rate=0.7, steps_to_success_median=40),
        dict(n_states=3, algorithm="nsg", alpha=3.0, success_rate=0.7, steps_to_success_median=40),
        dict(n_states=10, algorithm="nsg", alpha=0.1, success_rate=0.2,
             steps_to_success_median=inf),
        dict(n_states=10, algorithm="nsg", alpha=1.0, success_rate=0.2,
             steps_to_success_median=inf),
        dict(n_states=3, algorithm="kakade_ntd", alpha=0.1, success_rate=0.9,
             steps_to_success_median=50),
        dict(n_states=3, algorithm="kakade_ntd", alpha=1.0, success_rate=0.8,
             steps_to_success_median=10),
    ]  # fmt: skip
    assert choose_alphas(rows) == {(3, "nsg"): 1.0, (10, "nsg"): 0.1, (3, "kakade_ntd"): 0.1}


def test_sweep_is_one_population_on_held_out_mdps(tmp_path):
    """The sweep's MDPs come from seeds disjoint from the evaluation's; a one-α sweep is the
    scalar-α population on those MDPs bit for bit (the per-learner α tensor is the runner's
    α); with two α the rows report each block of learners, and ``run`` evaluates each
    algorithm at the chosen α and writes the sweep table with it marked."""
    cfg = ModelFreeNSGConfig(**{**TINY, "steps": 60, "pre_steps": 20, "sweep_mdps": 4})
    held, ev = make_mdps(3, cfg, held_out=True), make_mdps(3, cfg)
    assert held.P.shape[0] == 4 and not torch.equal(held.P, ev.P[:4])
    one = ModelFreeNSGConfig(**{**TINY, "steps": 60, "pre_steps": 20, "sweep_mdps": 4,
                                "sweep_alphas": [0.3]})  # fmt: skip
    rows, res = sweep_population("nsg", 3, one, seed=5)
    ref = run_population("nsg", 3, one, held, seed=5, alpha=0.3)
    assert torch.equal(res["average_reward"], ref["average_reward"])
    assert len(rows) == 1 and rows[0]["alpha"] == 0.3
    final = ref["average_reward"][-1]
    assert rows[0]["final_mean_R"] == pytest.approx(final.mean().item(), abs=1e-12)
    two = ModelFreeNSGConfig(**{**TINY, "steps": 60, "pre_steps": 20, "sweep_mdps": 4,
                                "sweep_alphas": [0.03, 1.0], "alpha_sweep": True})  # fmt: skip
    summary = run(two, tmp_path)
    with open(tmp_path / "alpha_sweep.csv") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 2 * 2  # algorithms × α
    chosen = choose_alphas(
        [{**r, "n_states": int(r["n_states"]), "alpha": float(r["alpha"]),
          "success_rate": float(r["success_rate"]),
          "steps_to_success_median": float(r["steps_to_success_median"])} for r in table]
    )  # fmt: skip
    for r in table:
        assert int(r["chosen"]) == int(chosen[3, r["algorithm"]] == float(r["alpha"]))
    for name in ("nsg", "kakade_ntd"):
        assert summary["alphas"]["3"][name] == chosen[3, name]


# ----- exact-LSD ablation ----------------------------------------------------------------------
def _torus_population(n: int):
    P, R, feats, theta = make_case("torus")
    mdp = FiniteMDP(
        P.expand(n, *P.shape), R.expand(n, *R.shape), feats.expand(n, *feats.shape),
        theta.expand(n, *theta.shape).clone(),
    )  # fmt: skip
    policy = SigmoidPolicy(3, population_shape=(n,), theta0=theta)
    return P, R, feats, mdp, policy


def test_exact_lsd_oracle_feeds_the_exact_lsd():
    """Ωᵀφ(s) = ∇ln d(s) at the current θ (Ω = Φ⁻¹L, exact to rounding: 1e-10), also after θ
    moves and ``refresh``; the relative error of the oracle is 0 and of Ω = 0 is 1."""
    P, R, feats, mdp, policy = _torus_population(2)
    critic = LSDCritic(3, 3, population_shape=(2,))
    oracle = ExactLSD(critic, policy, mdp.P, mdp.features)
    for _ in range(2):
        L = analyze(P, R, *policy.table(feats), natural=())["lsd"].detach()
        torch.testing.assert_close(critic.lsd(mdp.features), L, atol=1e-10, rtol=0)
        err = lsd_relative_error(critic.omega, policy, mdp)
        assert err.abs().max() < 1e-10
        with torch.no_grad():
            policy.theta.add_(torch.tensor([[0.5, -0.2, 0.1], [1.0, 0.0, -1.0]]))
        oracle.refresh()
    assert torch.allclose(
        lsd_relative_error(torch.zeros_like(critic.omega), policy, mdp),
        torch.ones(2, dtype=torch.float64),
    )


# Torus, θ fixed, 64 learners × 2000 steps (test_nsg's setup). Observed relative error of the
# population-mean ŵ to the exact F_sa⁻¹∇R: 0.024 ("mean") / 0.007 ("b"); asked test_nsg's own
# tolerance for this regression (exact LSD, learners' mean error), 0.14, while a wrong metric
# or target fails by far (‖nsg − kakade_npg‖/‖nsg‖ is 0.3-0.6 on these MDPs, test_nsg).
@pytest.mark.parametrize("baseline", ["mean", "b"])
def test_exact_lsd_ablation_is_the_exact_lsd_regression(baseline):
    """The ablation (ExactLSD on the policy's own basis) gives the same ŵ as test_nsg's
    exact-LSD regression on the one-hot basis (the same L(s) values in both, hence the same
    statistics: 1e-8), and its population mean is F_sa⁻¹∇R (``analyze(...)["nsg"]``)."""
    P, R, feats, mdp, policy = _torus_population(64)
    td = rollout(P, R, feats, policy, 2000, seed=1)
    critic = LSDCritic(3, 3, population_shape=(64,))
    ExactLSD(critic, policy, mdp.P, mdp.features)
    loss = NSGLoss(policy, critic, train_critic=False, baseline=baseline)
    ref = onehot_loss(policy, P, R, feats, exact_lsd=True, baseline=baseline)
    out, out_ref = loss(td), ref(td)
    w = out["nsg_estimate"]
    torch.testing.assert_close(w, out_ref["nsg_estimate"], atol=1e-8, rtol=1e-8)
    exact = analyze(P, R, *policy.table(feats))["nsg"][0].detach()
    rel = ((w.mean(0) - exact).norm() / exact.norm()).item()
    print(f"\n{baseline}: population-mean relative error {rel:.4f}")
    assert rel < 0.14


# ----- TD baseline, LSD-free target, per-learner ι ---------------------------------------------
def test_td_baseline_is_the_differential_value():
    """``baseline_fit="td"``: υᵀp = R̂ + ĥ(s) − ĥ(s') with ĥ the average-reward LSTD(0) fit, so
    on the torus (fixed θ, 64 learners × 2000 steps, population means) v·(φ(s) − φ(s')) is the
    exact h(s) − h(s') and R̂ is R (observed max errors 6e-4 and 8e-4). With ι = 0 and the
    LSD-free target (target_lsd=False) the population-mean ŵ is Kakade's F̄_a⁻¹∇R, with ι = 1
    and the exact LSD F_sa⁻¹∇R (E[L(s)δ] = 0 for the exact h; observed relative errors 0.002
    and 0.005). A mean of 64 × 2000 samples has a standard error ~1/8 of test_nsg's
    per-learner errors on the torus (0.04-0.1), so ~0.01: asked 0.01 for h and R, 0.05 for the
    directions, against ‖nsg − kakade_npg‖/‖nsg‖ of 0.3-0.6."""
    P, R, feats, mdp, policy = _torus_population(64)
    td = rollout(P, R, feats, policy, 2000, seed=2)
    an = analyze(P, R, *policy.table(feats))
    pi = policy.table(feats)[0][0].detach()
    rho, h, _ = differential_action_values(P, R, pi)
    k = NSGLoss(policy, baseline="b", baseline_fit="td", target_lsd=False, iota=0.0)
    out = k(td)
    ups = out["baseline_param"].mean(0)
    dh = feats @ ups[:3]  # ĥ(s) up to a constant
    err = ((dh[:, None] - dh[None, :]) - (h[:, None] - h[None, :])).abs().max().item()
    print(f"\nh differences: max error {err:.4f}; R̂ error {abs(ups[3] - rho).item():.4f}")
    assert err < 0.01 and abs(ups[3] - rho).item() < 0.01
    ka = an["kakade_npg"][0].detach()
    rel_k = ((out["nsg_estimate"].mean(0) - ka).norm() / ka.norm()).item()
    critic = LSDCritic(3, 3, population_shape=(64,))
    ExactLSD(critic, policy, mdp.P, mdp.features)
    nsg = NSGLoss(policy, critic, train_critic=False, baseline="b", baseline_fit="td",
                  target_lsd=False)  # fmt: skip
    ex = an["nsg"][0].detach()
    rel_n = ((nsg(td)["nsg_estimate"].mean(0) - ex).norm() / ex.norm()).item()
    print(f"kakade {rel_k:.4f}, nsg {rel_n:.4f}")
    assert rel_k < 0.05 and rel_n < 0.05


def test_per_learner_iota_equals_constructor_iota():
    """``set_iota`` with ι_i per learner gives learner i the ŵ of ``NSGLoss(iota=ι_i)`` on the
    same data (the same statistics and Ω; 1e-10), and ``metric()`` is that solve's Ā."""
    P, R, feats, _, policy = _torus_population(3)
    td = rollout(P, R, feats, policy, 300, seed=3)
    iotas = torch.tensor([0.0, 0.3, 1.0], dtype=torch.float64)
    mixed = NSGLoss(policy, baseline="b")
    mixed.set_iota(iotas)
    w = mixed(td)["nsg_estimate"]
    for i, iota in enumerate(iotas.tolist()):
        single = NSGLoss(policy, baseline="b", iota=iota)
        torch.testing.assert_close(w[i], single(td)["nsg_estimate"][i], atol=1e-10, rtol=1e-10)
    A, M = mixed.metric(), mixed.M
    torch.testing.assert_close(A[0], M[0, :3, :3] / M[0, 9, 9], atol=1e-12, rtol=0)  # Σψψᵀ/n
    with pytest.raises(ValueError, match=r"^iota"):
        mixed.set_iota(torch.tensor([0.0, 0.5, 1.5], dtype=torch.float64))
    with pytest.raises(ValueError, match=r"^baseline_fit"):
        NSGLoss(policy, baseline="mean", baseline_fit="td")
    with pytest.raises(ValueError, match=r"^target_lsd"):
        NSGLoss(policy, estimator="gradient", target_lsd=False)


class _Half:
    def __init__(self, omega: torch.Tensor) -> None:
        self.omega, self.n = omega, torch.ones(omega.shape[0], dtype=omega.dtype)

    def estimate(self) -> torch.Tensor:
        return self.omega


def test_split_half_iota_formula():
    """D = tr(ΔᵀWΔ)/(tr(Ω_AᵀWΩ_A) + tr(Ω_BᵀWΩ_B)) and ι = 2(1 − D)/(2 − D): halves that agree
    give ι = 1, Ω_B = 0 or Ω_B = −Ω_A (D = 1, D = 2 clipped) give 0, and Ω_B = Ω_A + Δ with
    W = I and ⟨Ω_A, Δ⟩ = 0, ‖Ω_A‖ = ‖Δ‖ = 1 gives D = ‖Δ‖²/(2‖Ω_A‖² + ‖Δ‖²) = 1/3, by hand."""
    P, R, feats, _, policy = _torus_population(4)
    td = rollout(P, R, feats, policy, 50, seed=4)
    loss = NSGLoss(policy, baseline="b")
    loss(td)
    rule = SplitHalfIota(loss, block=10)
    assert torch.equal(rule.iota, torch.zeros(4, dtype=torch.float64))  # no data yet
    loss.M[..., 3:6, 3:6] = torch.eye(3, dtype=torch.float64)  # W = I
    om = torch.zeros(4, 3, 3, dtype=torch.float64)
    om[:, 0, 0] = 1.0
    delta = torch.zeros_like(om)
    delta[:, 1, 1] = 1.0
    other = torch.stack([om[0], torch.zeros(3, 3, dtype=torch.float64), -om[2], om[3] + delta[3]])
    rule.halves = [_Half(om), _Half(other)]
    iota = rule.update()
    D3 = 1.0 / (2.0 + 1.0)
    expect = torch.tensor([1.0, 0.0, 0.0, 2 * (1 - D3) / (2 - D3)], dtype=torch.float64)
    torch.testing.assert_close(iota, expect, atol=1e-12, rtol=0)
    torch.testing.assert_close(loss.__dict__["_iota_now"], expect, atol=0, rtol=0)


def test_split_half_iota_grows_with_data():
    """On the torus with θ fixed (4 learners, blocks of 50 steps), ι is 0 until both halves
    have data and then rises toward 1 as their LSD estimates converge to the same Ω (the
    well-mixing torus: observed ι(200) 0.92-0.99, ι(3000) ≥ 0.995): asked ι(3000) > 0.99 and
    above ι(200) for every learner."""
    *_, mdp, policy = _torus_population(4)
    env = FiniteMDPEnv.from_mdp(mdp, seed=0, validate=False)
    loss = NSGLoss(policy, baseline="b")
    rule = SplitHalfIota(loss, block=50)
    seen = {}

    def hook(t, tr):
        rule.on_step(t, tr)
        if t + 1 in (200, 3000):
            seen[t + 1] = rule.iota.clone()

    torch.manual_seed(0)
    run_online(env, loss, steps=3000, lr=0.0, on_step=hook)
    print(f"\nι(200) {seen[200].tolist()}, ι(3000) {seen[3000].tolist()}")
    assert (seen[3000] > 0.99).all() and (seen[3000] > seen[200]).all()


# ----- the box ---------------------------------------------------------------------------------
def test_active_set_step_is_the_restricted_natural_step():
    """``free_step``: held logits (at the bound, metric gradient outward) get Δu = 0, the free
    ones solve G_FF Δu_F = g_F with g = G_u Δu (1e-10 relative); with no metric (NTD: Σψψᵀ is
    diagonal in the logits) the step is Δu with the held coordinates zeroed."""
    cfg = ModelFreeNSGConfig(**TINY, max_logit=2.0)
    mdp = make_mdps(3, cfg)
    g = torch.Generator().manual_seed(0)
    X = torch.randn(16, 3, 3, generator=g, dtype=torch.float64)
    G = X @ X.transpose(-1, -2) + 0.1 * torch.eye(3, dtype=torch.float64)

    u = torch.randn(16, 3, generator=g, dtype=torch.float64).clamp(-1.5, 1.5)
    u[:, 0] = 2.0  # the first logit at the upper bound, the others inside
    theta = torch.linalg.solve(mdp.features, u.unsqueeze(-1)).squeeze(-1)
    box = LogitBox(mdp.features, cfg.max_step, cfg.max_logit, active_set=True)
    step = torch.randn(16, 3, generator=g, dtype=torch.float64)
    out = box.free_step(step, theta, G)
    Phi, Pinv = mdp.features, torch.linalg.inv(mdp.features)
    du, du2 = Phi @ step.unsqueeze(-1), (Phi @ out.unsqueeze(-1)).squeeze(-1)
    Gu = Pinv.transpose(-1, -2) @ G @ Pinv
    gu = (Gu @ du).squeeze(-1)
    held = gu[:, 0] > 0
    assert 0 < held.sum() < 16
    assert (du2[held, 0].abs() < 1e-12).all()  # zero up to the round trip through Φ⁻¹
    resid = (Gu @ du2.unsqueeze(-1)).squeeze(-1) - gu
    # relative to g: G_u = Φ⁻ᵀGΦ⁻¹ has a condition number of ~1e5 here
    assert (resid[held][:, 1:].abs().amax(-1) < 1e-10 * gu[held].abs().amax(-1)).all()
    torch.testing.assert_close(out[~held], step[~held], atol=1e-12, rtol=0)
    out = (Phi @ box.free_step(step, theta).unsqueeze(-1)).squeeze(-1)
    heldd = du.squeeze(-1)[:, 0] > 0
    expect = torch.where(heldd.unsqueeze(-1) & (torch.arange(3) == 0), 0.0, du.squeeze(-1))
    torch.testing.assert_close(out, expect, atol=1e-10, rtol=0)


def test_exact_population_is_the_capped_exact_step():
    """One exact step with a box that does not bind is θ0 + min(1, max_step/‖αw‖)·αw with
    w = analyze(...)["nsg"] (the cap of the study); R(θ_1) agrees to rounding (1e-12)."""
    cfg = ModelFreeNSGConfig(**{**TINY, "n_mdps": 3, "max_logit": 600.0, "max_step": 0.05})
    mdp = make_mdps(3, cfg)
    R1 = exact_population("nsg", mdp, cfg, 1.0, 1, "clip")
    policy = SigmoidPolicy(3, population_shape=(3,), theta0=mdp.theta0)
    w = analyze(mdp.P, mdp.R, *policy.table(mdp.features))["nsg"].detach()
    step = w * (0.05 / w.norm(dim=-1, keepdim=True)).clamp(max=1.0)
    pi, _ = policy.table(mdp.features, theta=mdp.theta0 + step)
    torch.testing.assert_close(R1, average_reward(mdp.P, mdp.R, pi).detach(), atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match=r"^name"):
        exact_population("ntd", mdp, cfg, 1.0, 1, "clip")
