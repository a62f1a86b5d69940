"""Model-free NSG vs model-free Kakade NPG on random MDPs (tiny configurations)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_nsg.experiments.model_free_nsg import (
    ModelFreeNSGConfig,
    _Learner,
    make_loss,
    make_mdps,
    run,
    run_population,
)
from torchrl_nsg.modules import SigmoidPolicy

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
    learner = _Learner(torch.nn.Identity(), policy, mdp, 1, cfg)
    before = policy.theta.detach().clone()
    learner.theta_before = before
    with torch.no_grad():
        policy.theta.add_(torch.randn(16, 3, generator=torch.Generator().manual_seed(0)) * 5)
    learner.after_step()
    theta = policy.theta.detach()
    logits = (mdp.features @ theta.unsqueeze(-1)).squeeze(-1)
    assert (logits.abs() <= 2.0 + 1e-9).all()
    unclipped = learner.clipped == 0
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
