"""Figure 4.1: LSLSD(λ) on the stochastic torus against the exact LSD (ch. 4.4.1).

Numbers quoted below are from this seed (``seed=0``) at the sizes of each test; tolerances are
about twice the observed values, while a wrong estimator or a wrong Ω* gives O(1) errors.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_nsg.envs import torus
from torchrl_nsg.exact import analyze
from torchrl_nsg.experiments.fig4_1 import (
    Fig41Config,
    checkpoints,
    prop7_omega,
    relative_error,
    run,
)
from torchrl_nsg.modules import SigmoidPolicy

ROOT = Path(__file__).resolve().parents[1]


def _exact(S: int, e: int, N: int = 8):
    mdp = torus(S, n_features=e, batch_shape=(N,), generator=torch.Generator().manual_seed(5))
    pol = SigmoidPolicy(e, population_shape=(N,), theta0=mdp.theta0)
    with torch.no_grad():
        pi, sc = pol.table(mdp.features)
    ex = analyze(mdp.P, mdp.R, pi, sc, natural=())
    return mdp.features, ex["stationary"], ex["lsd"]


def test_prop7_omega_is_exact_with_proper_and_a_projection_with_deficient_features():
    Phi, d, L = _exact(7, 7)
    f_star = Phi @ prop7_omega(d, L, Phi)
    torch.testing.assert_close(f_star, L, rtol=1e-9, atol=1e-10)
    assert (relative_error(d, f_star, L) < 1e-18).all()
    Phi, d, L = _exact(7, 6)
    f_star = Phi @ prop7_omega(d, L, Phi)
    # d-weighted normal equations: the residual is D-orthogonal to every feature
    resid = d.unsqueeze(-1) * (L - f_star)
    torch.testing.assert_close(
        Phi.transpose(-1, -2) @ resid, torch.zeros(8, 6, 6, dtype=torch.float64), atol=1e-10, rtol=0
    )
    assert (relative_error(d, f_star, L) > 1e-4).all()  # 6 features cannot represent it


def test_checkpoints():
    assert checkpoints(1000, 1) == [1000]
    pts = checkpoints(1000, 10)
    assert pts[0] == 1 and pts[-1] == 1000 and pts == sorted(set(pts))


def test_errors_follow_the_thesis(tmp_path):
    """Observed (40 runs, 1500 steps): proper λ=0 0.026, λ=.9 0.12; deficient λ=0 0.10,
    λ=.9 0.13; panel A (3 states, 1500 steps) max |error| 0.016."""
    cfg = Fig41Config(
        n_runs=40, steps=1500, n_checkpoints=6, steps_a=1500, lams=[0.0, 0.9], plot=False
    )
    s = run(cfg, tmp_path)
    err = s["final_relative_error_mean"]
    print(json.dumps(s, indent=1))
    assert s["panel_a"]["final_max_abs_error"] < 0.1
    assert err["proper"]["0.0"] < 0.06
    # deficient features: λ = 0 keeps a bias that proper features do not have
    assert err["deficient"]["0.0"] > 2 * err["proper"]["0.0"]
    lines = (tmp_path / "fig4_1.csv").read_text().splitlines()
    assert len(lines) == 1 + 2 * 2 * len(checkpoints(1500, 6))
    rows = [ln.split(",") for ln in lines[1:] if ln.startswith("proper,7,0.0,")]
    assert float(rows[-1][4]) < float(rows[0][4])  # the error decreases with the steps


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"lams": [0.0, 1.0]}, "lams"),
        ({"lams": []}, "lams"),
        ({"n_runs": 0}, "n_runs"),
        ({"states": 2}, "states"),
        ({"feature_sets": {"big": 8}}, "feature_sets.big"),
        ({"q_low": 1.2}, "q_low"),
    ],
)
def test_bad_config(kwargs, field):
    with pytest.raises(ValueError, match=field):
        Fig41Config(**kwargs)


def test_entry_point_writes_figure(tmp_path):
    cmd = [
        sys.executable,
        str(ROOT / "trainers" / "fig4_1.py"),
        f"hydra.run.dir={tmp_path}",
        "n_runs=8",
        "steps=200",
        "steps_a=200",
        "n_checkpoints=4",
        "lams=[0.0,0.3]",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "fig4_1.png").stat().st_size > 10_000
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary["final_relative_error_mean"]) == {"proper", "deficient"}
    bad = subprocess.run([*cmd, "lams=[1.0]"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "lams" in bad.stderr
