"""Figures 5.3–5.5 (random-MDP study): the fast exact layer it runs on (analytic logit Hessian,
line-search cache, per-learner step sizes) against the reference paths, and the experiment's
outputs on tiny overrides."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_nsg.envs.generators import random_mdp
from torchrl_nsg.exact import hessian, pseudo_newton_direction
from torchrl_nsg.exact.analysis import sigmoid_logit_hessian
from torchrl_nsg.experiments.exact_metrics import plateau_extent
from torchrl_nsg.experiments.fig5_3 import Fig53Config, PopulationSGD, learn, run
from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.objectives import ExactMetricLoss

ROOT = Path(__file__).resolve().parents[1]


def _mdp(S: int, N: int, seed: int):
    return random_mdp(S, batch_shape=(N,), generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("S", [3, 8])
def test_analytic_logit_hessian_matches_double_backprop(S):
    """Φᵀ H_u Φ against autograd's n backward passes (which differentiate the dense solves):
    agreement to 1e-9 relative (both are exact; the dense-solve derivatives carry cond·ε)."""
    m = _mdp(S, 6, S)
    pol = SigmoidPolicy(S, population_shape=(6,), theta0=m.theta0)
    H_ref = hessian(m.P, m.R, lambda th: pol.table(m.features, th)[0], m.theta0)
    pi = pol.table(m.features)[0].detach()
    H_u = sigmoid_logit_hessian(m.P, m.R, pi)
    assert torch.equal(H_u, H_u.transpose(-1, -2))  # symmetrized
    H = m.features.transpose(-1, -2) @ H_u @ m.features
    err = (H - H_ref).abs().amax((-1, -2)) / H_ref.abs().amax((-1, -2))
    assert err.max() < 1e-9


def test_newton_loss_direction_equals_reference():
    m = _mdp(6, 5, 1)
    pol = SigmoidPolicy(6, population_shape=(5,), theta0=m.theta0)
    loss = ExactMetricLoss(pol, m.P, m.R, m.features, metric="newton")
    _, grad, w = loss._analyze()
    H = hessian(m.P, m.R, lambda th: pol.table(m.features, th)[0], m.theta0)
    w_ref, _ = pseudo_newton_direction(H, grad)
    torch.testing.assert_close(w, w_ref, rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("metric", ["identity", "kakade", "nsg", "newton"])
def test_line_search_cache_is_the_fresh_analysis(metric):
    """After a step, the forward reuses d from the line search; it equals a fresh GTH pass at the
    same θ to rounding (bit for bit for learners accepted at the full step; a learner accepted
    after halving was evaluated in a smaller batch, whose vectorized kernels may round the last
    bit differently), so the directions agree to rounding × conditioning; R never decreased."""
    m = _mdp(7, 16, 2)
    pol = SigmoidPolicy(7, population_shape=(16,), theta0=m.theta0)
    loss = ExactMetricLoss(pol, m.P, m.R, m.features, metric=metric, step_rule="metric_length")
    opt = torch.optim.SGD(pol.parameters(), lr=1.0)  # large steps: the line search is exercised
    R_prev = None
    for _ in range(4):
        out = loss()
        if R_prev is not None:
            assert (out["average_reward"] >= R_prev - 1e-12 * (R_prev.abs() + 1)).all()
        R_prev = out["average_reward"]
        opt.zero_grad()
        out["loss_actor"].backward()
        opt.step()
        loss.after_step()
    assert loss._cache is not None
    d_c = loss._cache[1]
    out_c, grad_c, w_c = loss._analyze()  # cached d
    out_f, grad_f, w_f = loss._analyze()  # fresh d (the cache is consumed)
    assert torch.equal(out_c["stationary"], d_c)
    d_err = ((d_c - out_f["stationary"]).abs() / out_f["stationary"]).max().item()
    g_err = ((grad_c - grad_f).norm(dim=-1) / grad_f.norm(dim=-1)).max().item()
    w_err = ((w_c - w_f).norm(dim=-1) / w_f.norm(dim=-1)).max().item()
    # measured: d ≤ 3e-16; ∇R and w ≤ 4.5e-10 (nsg: after four unit-length steps some states
    # are nearly saturated, and the advantage solve amplifies last-bit changes of d); 20× margin
    assert d_err < 1e-14 and g_err < 1e-8 and w_err < 1e-8


def test_population_sgd_equals_separate_runs():
    """One population over a grid of step sizes = separate SGD runs, and a shorter horizon is a
    prefix of a longer one (the sweep reads every T from one run)."""
    m = _mdp(5, 3, 4)
    lrs = torch.tensor([0.05, 0.3], dtype=torch.float64)
    rep = lambda t: t.repeat(2, *([1] * (t.ndim - 1)))  # noqa: E731
    curve, _ = learn(
        rep(m.P), rep(m.R), rep(m.features), rep(m.theta0), "nsg", lrs.repeat_interleave(3), 12
    )
    for k, lr in enumerate(lrs.tolist()):
        pol = SigmoidPolicy(5, population_shape=(3,), theta0=m.theta0)
        loss = ExactMetricLoss(pol, m.P, m.R, m.features, metric="nsg", step_rule="metric_length")
        opt = torch.optim.SGD(pol.parameters(), lr=lr)
        ref = []
        for _ in range(12):
            out = loss()
            ref.append(out["average_reward"].detach())
            opt.zero_grad()
            out["loss_actor"].backward()
            opt.step()
            loss.after_step()
        torch.testing.assert_close(
            curve[:12, 3 * k : 3 * k + 3], torch.stack(ref), rtol=1e-12, atol=0
        )
    short, _ = learn(m.P, m.R, m.features, m.theta0, "kakade", 0.3, 5)
    long, _ = learn(m.P, m.R, m.features, m.theta0, "kakade", 0.3, 12)
    assert torch.equal(short, long[:6])
    opt = PopulationSGD([torch.zeros(2, 1, requires_grad=True)], torch.tensor([1.0, 2.0]))
    assert opt.param_groups[0]["lr"].shape == (2,)


def _tiny(**kw) -> Fig53Config:
    base = dict(
        sizes=[3, 5],
        n_mdps=12,
        steps=25,
        example_size=4,
        example_theta0=2,
        sweep_sizes=[4],
        sweep_mdps=6,
        sweep_lrs=[0.1, 0.5],
        sweep_steps=[5, 25],
        plot=False,
    )
    base.update(kw)
    return Fig53Config(**base)


def test_run_tables_are_the_curves_statistics(tmp_path):
    """The study's success rate and PE are those of the learners' exact curves (rerun one size
    here through ``learn`` with the study's seed), and the sweep grid is complete."""
    cfg = _tiny()
    summary = run(cfg, tmp_path)
    assert set(summary["study"]) == {"3", "5"}
    m = _mdp(5, 12, 1000 * cfg.seed + 5)
    curve, _ = learn(m.P, m.R, m.features, m.theta0, "nsg", cfg.lr, cfg.steps)
    row = summary["study"]["5"]["nsg"]
    assert row["success_rate"] == pytest.approx((curve[-1] > 0.95).double().mean().item(), abs=0)
    assert row["pe_mean"] == pytest.approx(plateau_extent(curve).mean().item(), rel=1e-12)
    assert len(summary["sweep"]["table"]) == 1 * 4 * 2 * 2
    assert summary["sweep"]["best"]["lr"] in cfg.sweep_lrs
    for S in ("3", "5"):
        for metric in cfg.metrics:
            r = summary["study"][S][metric]
            assert 0 <= r["success_rate"] <= 1 and r["pe_mean"] >= 0 and r["diverged"] == 0
    lines = (tmp_path / "fig5_4_5.csv").read_text().splitlines()
    assert len(lines) == 1 + 2 * 4
    assert json.loads((tmp_path / "summary.json").read_text())["n_mdps"] == 12


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"sizes": [1]}, "sizes"),
        ({"n_mdps": 0}, "n_mdps"),
        ({"metrics": ["hessian"]}, "metrics"),
        ({"step_rule": "adam"}, "step_rule"),
        ({"lr": -1.0}, "lr"),
        ({"sweep_lrs": [0.1, 0.0]}, r"sweep_lrs\[1\]"),
        ({"success_threshold": 1.0}, "success_threshold"),
    ],
)
def test_bad_config(kwargs, field):
    with pytest.raises(ValueError, match=field):
        Fig53Config(**kwargs)


def test_entry_point_writes_figures(tmp_path):
    cmd = [
        sys.executable,
        str(ROOT / "trainers" / "fig5_3.py"),
        f"hydra.run.dir={tmp_path}",
        "sizes=[3,4]",
        "n_mdps=4",
        "steps=10",
        "example_size=3",
        "example_theta0=1",
        "run_sweep=false",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    for name in ("fig5_3.png", "fig5_4.png", "fig5_5.png"):
        assert (tmp_path / name).stat().st_size > 10_000
    assert json.loads((tmp_path / "summary.json").read_text())["steps"] == 10
    bad = subprocess.run([*cmd, "+colour=red"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "colour" in bad.stderr
