"""Figures 3.4/3.5: NTD vs NAC on Kakade's two-state MDP with redundant random features."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_nsg.experiments.fig3_4 import (
    Fig34Config,
    initial_theta,
    random_features,
    run,
    simulate,
    success_mask,
)

ROOT = Path(__file__).resolve().parents[1]


def test_features_and_minimum_norm_theta0():
    g = torch.Generator().manual_seed(3)
    for n in (2, 5, 100):
        phi = random_features(7, n, g)
        assert phi.shape == (7, 2, n) and bool((phi >= 0).all())
        torch.testing.assert_close(phi.norm(dim=-1), torch.ones(7, 2, dtype=phi.dtype))
        theta0 = initial_theta(phi)
        logits = (phi @ theta0.unsqueeze(-1)).squeeze(-1)
        target = torch.tensor([1.4, -2.2], dtype=phi.dtype).expand(7, 2)
        torch.testing.assert_close(logits, target, rtol=0, atol=1e-10)
        # minimum norm: θ0 lies in the row space of Φ = [φ(s1); φ(s2)]
        proj = phi.transpose(-1, -2) @ torch.linalg.pinv(phi.transpose(-1, -2))
        torch.testing.assert_close(
            (proj @ theta0.unsqueeze(-1)).squeeze(-1), theta0, rtol=0, atol=1e-10
        )


def test_success_is_log_odds_s1_negative_and_s2_above_five():
    cfg = Fig34Config()
    logits = torch.tensor([[-0.1, 5.1], [0.1, 9.0], [-3.0, 4.9], [1.4, -2.2]])
    assert success_mask(logits, cfg).tolist() == [True, False, False, False]


@pytest.mark.parametrize("algo", ["NTD", "NAC"])
def test_first_success_step_is_recorded(algo):
    """With a lenient criterion (θᵀφ(s2) > −1.5, i.e. s2's self-loop made more likely than at θ0,
    whose log-odds is −2.2) and larger steps, at least 5 of 6 runs of each learner succeed within
    400 steps on 5-dim features (observed: NTD 6/6, NAC 5/6 after 51–143 steps); the loop stops
    once all have succeeded."""
    cfg = Fig34Config(
        n_runs=6,
        max_steps=400,
        s1_below=50.0,
        s2_above=-1.5,
        ntd_alpha_theta=0.01,
        nac_alpha_theta=0.01,
        plot=False,
    )
    phi = random_features(6, 5, torch.Generator().manual_seed(1))
    res = simulate(algo, phi, cfg, seed=2)
    first = res["first_success"]
    ok = first > 0
    assert int(ok.sum()) >= 5, first
    if bool(ok.all()):
        assert res["steps_run"] == int(first.max())
    else:
        assert res["steps_run"] == 400
    assert not bool(res["diverged"].any())
    assert bool((res["final_logits"][ok, 1] > -2.2).all())


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"dims": [1]}, "dims"),
        ({"dims": []}, "dims"),
        ({"n_runs": 0}, "n_runs"),
        ({"max_steps": -3}, "max_steps"),
        ({"algorithms": ["PG"]}, "algorithms"),
        ({"gamma": 1.0}, "gamma"),
        ({"nac_beta": 1.5}, "nac_beta"),
        ({"ntd_alpha_w": 0.0}, "ntd_alpha_w"),
        ({"nac_angle": 4.0}, "nac_angle"),
        ({"nac_rcond": 0.0}, "nac_rcond"),
        ({"wall_limit_s": -1.0}, "wall_limit_s"),
    ],
)
def test_bad_config(kwargs, field):
    with pytest.raises(ValueError, match=field):
        Fig34Config(**kwargs)


def test_defaults_are_table_3_3():
    cfg = Fig34Config()
    assert cfg.dims == [2, 5, 15, 50, 100] and cfg.n_runs == 100 and cfg.max_steps == 50_000
    assert (cfg.ntd_beta, cfg.ntd_alpha_theta, cfg.ntd_alpha_w, cfg.ntd_alpha_v) == (
        1.0,
        0.0003,
        0.5,
        0.2,
    )
    assert (cfg.nac_beta, cfg.nac_alpha_theta, cfg.nac_rcond) == (0.999, 0.001, 1e-10)
    assert math.isclose(cfg.nac_angle, math.pi / 180)


def test_run_writes_csv_and_summary(tmp_path):
    cfg = Fig34Config(dims=[2, 15], n_runs=4, max_steps=30, plot=False)
    summary = run(cfg, tmp_path)
    lines = (tmp_path / "fig3_4.csv").read_text().splitlines()
    assert len(lines) == 1 + 2 * 2
    for n in ("2", "15"):
        entry = summary["per_n"][n]
        # 30 steps at Table 3.3's step sizes: no run can reach the optimum yet
        assert entry["NTD"]["success_rate"] == 0.0 and entry["NAC"]["success_rate"] == 0.0
        assert entry["NTD"]["steps_run"] == 30 and entry["NTD"]["median_steps"] is None
        assert entry["ratio_NAC_over_NTD"]["wall_per_step"] > 0
    assert json.loads((tmp_path / "summary.json").read_text())["config"]["n_runs"] == 4


def test_entry_point_writes_figure(tmp_path):
    cmd = [
        sys.executable,
        str(ROOT / "trainers" / "fig3_4.py"),
        f"hydra.run.dir={tmp_path}",
        "dims=[2,5]",
        "n_runs=3",
        "max_steps=20",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "fig3_4.png").stat().st_size > 10_000
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary["per_n"]) == {"2", "5"}
    bad = subprocess.run([*cmd, "n_runs=0"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "config error" in bad.stderr and "n_runs" in bad.stderr
    bad = subprocess.run([*cmd, "+colour=red"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "colour" in bad.stderr


def test_nac_basis_spans_the_joint_features():
    from torchrl_nsg.experiments.fig3_4 import nac_basis
    from torchrl_nsg.modules import SigmoidPolicy

    phi = random_features(4, 15, torch.Generator().manual_seed(5))
    Q = nac_basis(phi)
    assert Q.shape == (4, 30, 4)
    torch.testing.assert_close(
        Q.transpose(-1, -2) @ Q, torch.eye(4, dtype=Q.dtype).expand(4, 4, 4), rtol=0, atol=1e-12
    )
    policy = SigmoidPolicy(15, population_shape=(4,), theta0=initial_theta(phi))
    for s in (0, 1):
        for a in (0, 1):
            obs = phi[:, s]
            x = torch.cat([policy.score(obs, torch.full((4,), a)).detach(), obs], -1)
            res = x - (Q @ (Q.transpose(-1, -2) @ x.unsqueeze(-1))).squeeze(-1)
            assert float(res.abs().max()) <= 1e-12


@pytest.mark.parametrize("n", [5, 15])
def test_nac_subspace_run_equals_full_solve_run(n):
    """Same seed, same features: the subspace solve (default) and the full 2n×2n SVD solve give
    the same runs up to rounding, with one known exception. Their estimates agree to ~1e-13
    relative (tests/test_nac_subspace.py), but while a run has only seen s₁'s self-loop the exact
    ŵ is 0 and both solvers return rounding noise (‖ŵ‖ ~ 1e-11) whose direction decides Peters'
    angle test; a noise ŵ confined to span{φ} (subspace) or spread over Rⁿ (full) can then pass
    the test at different steps, and one genuine update is taken by one solver only. Observed
    over these 6 runs × 300 steps: first-success steps identical in 6/6 runs at both n; final
    logits equal to ≤ 5.5e-7 in 6/6 runs at n = 5 and 5/6 at n = 15 (run 0: 0.037, one such
    update at step 6). Asserted: ≥ 5/6 equal first-success steps and ≥ 5/6 runs within 1e-5."""
    base = dict(
        n_runs=6,
        max_steps=300,
        s1_below=50.0,
        s2_above=-1.5,
        nac_alpha_theta=0.01,
        algorithms=["NAC"],
        plot=False,
    )
    phi = random_features(6, n, torch.Generator().manual_seed(n))
    sub = simulate("NAC", phi, Fig34Config(**base), seed=4)
    full = simulate("NAC", phi, Fig34Config(**base, nac_basis=False), seed=4)
    assert int((sub["first_success"] == full["first_success"]).sum()) >= 5
    assert int((sub["first_success"] > 0).sum()) >= 2  # some successes, so steps are compared
    gap = (sub["final_logits"] - full["final_logits"]).abs().max(-1).values
    assert int((gap <= 1e-5).sum()) >= 5, gap


def test_run_reports_the_full_solve_cost(tmp_path):
    cfg = Fig34Config(dims=[5], n_runs=3, max_steps=40, nac_full_timing_steps=10, plot=False)
    entry = run(cfg, tmp_path)["per_n"]["5"]
    nac, ntd = entry["NAC"], entry["NTD"]
    assert nac["nac_solver"] == "subspace" and nac["full_timing_steps"] == 10
    assert ntd["nac_solver"] is None and ntd["full_timing_steps"] is None
    assert ntd["thesis_wall_per_run_step_s"] == ntd["wall_per_run_step_s"]
    ratio = entry["ratio_NAC_over_NTD"]
    assert math.isclose(
        ratio["wall_per_step"], nac["thesis_wall_per_run_step_s"] / ntd["wall_per_run_step_s"]
    )
    assert math.isclose(
        ratio["wall_per_step_as_run"], nac["wall_per_run_step_s"] / ntd["wall_per_run_step_s"]
    )
    cfg = Fig34Config(dims=[5], n_runs=3, max_steps=20, nac_basis=False, plot=False)
    nac = run(cfg, tmp_path / "full")["per_n"]["5"]["NAC"]
    assert nac["nac_solver"] == "full" and nac["full_timing_steps"] is None
    assert nac["thesis_wall_per_run_step_s"] == nac["wall_per_run_step_s"]


@pytest.mark.parametrize(
    "kwargs,field",
    [({"nac_full_timing_steps": 0}, "nac_full_timing_steps"), ({"nac_basis": "yes"}, "nac_basis")],
)
def test_bad_nac_solver_config(kwargs, field):
    with pytest.raises(ValueError, match=field):
        Fig34Config(**kwargs)
