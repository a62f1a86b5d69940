"""Figures 4.4/4.5: policy optimization on the fig 4.2 MDP over a learning-rate sweep."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_nsg.exact import average_reward
from torchrl_nsg.experiments.fig4_4 import Fig44Config, make_mdps, run, run_population
from torchrl_nsg.modules import SigmoidPolicy

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """64 learners, 150 updates after 50 pre-learning steps, α ∈ {0.001, 0.08}, all four
    algorithms (~7 s). Observed (seed 0): initial mean R 0.060; final at α = .08: LSLSD-PG:b
    0.591, b* 0.598, Actor-Critic:V 0.226, GPOMDP:V 0.047; at α = .001 all within 0.03 of the
    start. Learner spread of the final R ~0.3-0.45, i.e. a standard error of the mean ~0.05."""
    out = tmp_path_factory.mktemp("fig4_4")
    cfg = Fig44Config(n_runs=64, steps=150, alphas=[0.001, 0.08], plot=False, progress=False)
    return cfg, out, run(cfg, out)


def test_initial_reward_is_the_exact_reward_at_theta0(small):
    """Pre-learning (α = 0) leaves θ0 untouched: row 0 is R(θ0) of each learner's own MDP, the
    same for every (algorithm, α) population (common MDP draws and θ0)."""
    cfg, _, summary = small
    mdp = make_mdps(cfg)
    policy = SigmoidPolicy(3, population_shape=(cfg.n_runs,), theta0=mdp.theta0)
    with torch.no_grad():
        r0 = average_reward(mdp.P, mdp.R, policy.table(mdp.features)[0])
    assert abs(summary["initial_mean_R"] - r0.mean().item()) < 1e-12
    res = run_population("konda_v", 0.05, Fig44Config(n_runs=64, steps=3), mdp, seed=9)
    torch.testing.assert_close(res["average_reward"][0], r0, atol=1e-12, rtol=0)
    assert res["step"].tolist()[-1] == 3 and res["average_reward"].shape[-1] == 64


def test_lslsd_pg_learns_and_beats_the_discounted_methods(small):
    _, _, s = small
    r0, fin = s["initial_mean_R"], s["final_mean_R"]
    for name in ("lslsd_b", "lslsd_b_star"):
        assert fin[name]["0.08"] > r0 + 0.3, fin
    assert fin["lslsd_b_star"]["0.08"] > fin["konda_v"]["0.08"] + 0.15, fin
    assert fin["lslsd_b_star"]["0.08"] > fin["gpomdp_v"]["0.08"] + 0.3, fin
    for name in fin:
        assert abs(fin[name]["0.001"] - r0) < 0.06, fin  # a tiny rate barely moves
    assert s["best_alpha"]["lslsd_b_star"] == 0.08
    assert all(n == 0 for per in s["n_diverged"].values() for n in per.values())


def test_outputs(small):
    _, out, s = small
    with open(out / "fig4_4.csv") as fh:
        rows = list(csv.DictReader(fh))
    # record grid: every 150 // 40 = 3 updates (0 ... 147) and the final one (150)
    assert len(rows) == 4 * 2 * (50 + 1)
    steps = sorted({int(r["step"]) for r in rows})
    assert steps[:3] == [0, 3, 6] and steps[-1] == 150
    last = [r for r in rows if r["algorithm"] == "lslsd_b" and r["alpha"] == "0.08"][-1]
    assert abs(float(last["mean_R"]) - s["final_mean_R"]["lslsd_b"]["0.08"]) < 1e-5
    assert json.loads((out / "summary.json").read_text())["best_alpha"] == s["best_alpha"]


def test_slices_hold_the_policy_and_count_env_steps():
    """T = 5: pre-learning is ceil(50/5) slices, 4 updates are 20 env steps."""
    cfg = Fig44Config(n_runs=8, steps=4, slice_len=5, n_records=2, progress=False)
    res = run_population("lslsd_b_star", 0.1, cfg, make_mdps(cfg), seed=3)
    assert res["step"].tolist() == [0, 10, 20]
    assert torch.isfinite(res["average_reward"]).all()


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"n_runs": 0}, "n_runs"),
        ({"steps": 1.5}, "steps"),
        ({"pre_steps": -1}, "pre_steps"),
        ({"alphas": []}, "alphas"),
        ({"alphas": [0.1, -0.1]}, r"alphas\[1\]"),
        ({"algorithms": ["nac"]}, "algorithms"),
        ({"algorithms": ["konda_v", "konda_v"]}, "algorithms"),
        ({"beta": 1.5}, "beta"),
        ({"gamma": 1.0}, "gamma"),
    ],
)
def test_bad_config(kwargs, field):
    with pytest.raises(ValueError, match=field):
        Fig44Config(**kwargs)


def test_entry_point_writes_figures(tmp_path):
    cmd = [
        sys.executable,
        str(ROOT / "trainers" / "fig4_4.py"),
        f"hydra.run.dir={tmp_path}",
        "n_runs=8",
        "steps=20",
        "n_records=4",
        "alphas=[0.02,0.08]",
        "progress=false",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    for name in ("fig4_4.png", "fig4_5.png"):
        assert (tmp_path / name).stat().st_size > 10_000
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary["best_alpha"]) == {"lslsd_b", "lslsd_b_star", "gpomdp_v", "konda_v"}
    bad = subprocess.run([*cmd, "+colour=red"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "colour" in bad.stderr
    bad = subprocess.run([*cmd, "alphas=[-1.0]"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "alphas[0]" in bad.stderr
