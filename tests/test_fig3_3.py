"""Figure 3.3: NTD at several β and Kimura's actor-critic on Kakade's two-state MDP."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_nsg.envs.generators import kakade_two_state
from torchrl_nsg.exact import average_reward
from torchrl_nsg.experiments._common import record_grid
from torchrl_nsg.experiments.fig3_3 import Fig33Config, _setting, run
from torchrl_nsg.modules import SigmoidPolicy

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_record_grid():
    grid = record_grid(1000, 20)
    assert grid[0] == 0 and grid[-1] == 1000 and 1 in grid
    assert grid == sorted(set(grid)) and len(grid) <= 21


def test_ntd_beta0_is_kimura_lambda0():
    """With β = 0, ŵ = α_w δ_v ψ_t each step, so NTD(α_θ) is Kimura's AC at λ = 0 with step
    α_θ α_w: Table 3.2's pair (.3 with α_w = .1, and .03) gives the same trajectories (same
    seeds, same critic)."""
    cfg = Fig33Config(n_runs=3, progress=False, plot=False)
    grid = record_grid(150, 10)
    ntd = _setting(cfg, "ntd", 0.0, 0.3, grid)
    ac = _setting(cfg, "ac", 0.0, 0.03, grid)
    torch.testing.assert_close(ntd["theta"], ac["theta"], atol=1e-12, rtol=0)
    assert (ntd["theta"][-1] - ntd["theta"][0]).abs().max() > 1e-3  # it did learn


def test_compiled_chunks_keep_the_beta0_identity(monkeypatch):
    """``compile=true`` runs both populations through run_online's compiled chunks (here with
    ``torch.compile`` replaced by the identity, so the chunk path runs eagerly in the default
    suite): the β = 0 NTD / λ = 0 AC identity above holds on that path too, per-learner β and
    λ (two settings per population) included."""
    import torchrl_nsg._compiled as compiled

    monkeypatch.setattr(compiled.torch, "compile", lambda fn, **kwargs: fn)
    monkeypatch.setattr(compiled, "_CACHE", {})
    monkeypatch.setattr(compiled, "_COMPILE_SECONDS", {})
    cfg = Fig33Config(n_runs=3, progress=False, plot=False, compile=True)
    grid = record_grid(150, 10)
    ntd = _setting(cfg, "ntd", [0.0, 0.0], [0.3, 0.3], grid)
    ac = _setting(cfg, "ac", [0.0, 0.0], [0.03, 0.03], grid)
    assert {k[2] for k in compiled._CACHE} == {"NTDLoss", "KimuraACLoss"}  # the chunk path ran
    torch.testing.assert_close(ntd["theta"], ac["theta"], atol=1e-12, rtol=0)
    assert (ntd["theta"][-1] - ntd["theta"][0]).abs().max() > 1e-3
    eager = _setting(Fig33Config(n_runs=3, progress=False, plot=False), "ntd", 0.0, 0.3, grid)
    assert not torch.equal(ntd["theta"][:, :3], eager["theta"])  # its own draws, not eager's


def test_settings_share_one_population():
    """Two β settings in one population: each learner gets its setting's α_θ (a tiny α_θ
    keeps θ0 to 1e-9 while the other setting's learners move)."""
    cfg = Fig33Config(n_runs=3, progress=False, plot=False)
    res = _setting(cfg, "ntd", [0.0, 0.0], [0.3, 1e-12], record_grid(150, 10))
    theta = res["theta"]
    assert theta.shape[1] == 6
    moved = (theta[-1] - theta[0]).abs().amax(-1)
    assert (moved[:3] > 1e-3).all() and (moved[3:] < 1e-9).all()


def test_run_outputs(tmp_path):
    cfg = Fig33Config(
        steps=200,
        n_runs=3,
        n_records=10,
        betas=[1.0],
        ntd_alpha_theta=[4.5e-5],
        lams=[0.9],
        ac_alpha_theta=[0.005],
        progress=False,
        plot=False,
    )
    summary = run(cfg, tmp_path)
    rows = list(csv.DictReader((tmp_path / "fig3_3.csv").read_text().splitlines()))
    n_grid = len(record_grid(200, 10))
    assert len(rows) == 2 * n_grid
    mdp = kakade_two_state()
    r0 = average_reward(mdp.P, mdp.R, SigmoidPolicy(2, theta0=mdp.theta0).table(mdp.features)[0])
    assert abs(float(rows[0]["R_mean"]) - r0.item()) < 1e-6  # exact R(θ0) ≈ 0.69, on the plateau
    assert abs(r0.item() - 0.69) < 0.01
    assert float(rows[0]["theta1_mean"]) == pytest.approx(1.4)
    # 200 steps at these step sizes cannot leave the plateau
    assert summary["steps_to_threshold"]["ntd_beta"]["1"] is None
    assert summary["on_plateau"] == {"ntd_beta": [1.0], "ac_lambda": [0.9]}
    assert json.loads((tmp_path / "summary.json").read_text())["n_runs"] == 3


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"steps": 0}, "steps"),
        ({"betas": [1.5], "ntd_alpha_theta": [1e-4]}, r"betas\[0\]"),
        ({"betas": [1.0, 0.9]}, "ntd_alpha_theta"),
        ({"ac_alpha_theta": [0.03, 0.015, 0.005, 0.004, -1.0]}, r"ac_alpha_theta\[4\]"),
        ({"gamma": 1.0}, "gamma"),
        ({"compile": "yes"}, "compile"),
    ],
)
def test_bad_config(kwargs, field):
    with pytest.raises(ValueError, match=field):
        Fig33Config(**kwargs)


def test_entry_point_writes_figure(tmp_path):
    cmd = [
        sys.executable,
        str(ROOT / "trainers" / "fig3_3.py"),
        f"hydra.run.dir={tmp_path}",
        "steps=50",
        "n_runs=2",
        "n_records=5",
        "betas=[1.0]",
        "ntd_alpha_theta=[4.5e-5]",
        "lams=[0.5]",
        "ac_alpha_theta=[0.015]",
        "progress=false",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "fig3_3.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "summary.json").read_text())["steps"] == 50
    bad = subprocess.run([*cmd, "alpha_w=-1"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "alpha_w" in bad.stderr
