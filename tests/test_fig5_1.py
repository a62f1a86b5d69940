"""Figure 5.1: metric ellipses on Kakade's two-state MDP."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_nsg.experiments.fig5_1 import Fig51Config, _ellipse, _grid, metric_ellipses, run

ROOT = Path(__file__).resolve().parents[1]


def test_ellipses_are_the_unit_distance_sets():
    q = metric_ellipses(_grid(-3.0, 3.0, 3))
    for name, eps2 in [("F_sa", 0.14), ("F_a", 0.12), ("I", 0.35)]:
        for G in q[name]:
            pts = _ellipse(G, eps2)
            dist = torch.einsum("ki,ij,kj->k", pts, G, pts)
            torch.testing.assert_close(dist, torch.full_like(dist, eps2), rtol=1e-10, atol=0)


def test_fsa_minor_axis_follows_the_stationary_distribution(tmp_path):
    """The thesis's reading of fig 5.1: F_sa's stiffest direction follows ∇θ ln d(1)/d(2);
    measured on the 7×7 grid over [-6, 6]²: mean |cos| 0.998 for F_sa against 0.909 for F̄_a."""
    summary = run(Fig51Config(plot=False), tmp_path)
    align = summary["alignment_mean_abs_cos"]
    assert align["F_sa"] > 0.99
    assert align["F_sa"] > align["F_a"] + 0.05
    assert align["I"] is None
    lines = (tmp_path / "fig5_1.csv").read_text().splitlines()
    assert len(lines) == 1 + 3 * 49


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"theta_max": -7.0}, "theta_max"),
        ({"n_centres": 0}, "n_centres"),
        ({"eps2": {"F_x": 1.0}}, "eps2"),
        ({"eps2": {"I": -1.0}}, "eps2.I"),
    ],
)
def test_bad_config(kwargs, field):
    with pytest.raises(ValueError, match=field):
        Fig51Config(**kwargs)


def test_entry_point_writes_figure(tmp_path):
    cmd = [
        sys.executable,
        str(ROOT / "trainers" / "fig5_1.py"),
        f"hydra.run.dir={tmp_path}",
        "n_centres=3",
        "n_shade=20",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "fig5_1.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "summary.json").read_text())["eps2"]["F_sa"] == 0.14
    bad = subprocess.run([*cmd, "+colour=red"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "colour" in bad.stderr
