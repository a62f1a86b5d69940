"""Figure 4.3: angles of PG estimates to the exact ∇R on the fig 4.2 MDP (ch. 4.4.2).

Numbers quoted are from ``seed=0`` at the test's sizes; tolerances about twice the observed.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_nsg.experiments.fig4_3 import ESTIMATORS, Fig43Config, _stats, angle_curves, run

ROOT = Path(__file__).resolve().parents[1]


def test_stats_skip_undefined_angles():
    a = torch.tensor([[1.0, 3.0, math.nan]], dtype=torch.float64)
    mean, std, n = _stats(a)
    assert mean.item() == 2.0 and n.item() == 2
    assert math.isclose(std.item(), math.sqrt(2.0))


def test_lslsd_with_baselines_beats_the_discounted_comparators(tmp_path):
    """Observed (150 runs, 300 steps): mean angle none 72°, b 4.1°, b* 3.3°, GPOMDP:V 64°,
    AC:V 66°; exact angle between ∇^γR (γ = .95) and ∇R 54° on average: the discounted
    estimators stay near that floor."""
    s = run(Fig43Config(n_runs=150, steps=300, n_checkpoints=4, plot=False), tmp_path)
    print(json.dumps(s, indent=1))
    final = s["final"]
    assert set(final) == set(ESTIMATORS)
    assert s["smallest_mean"] in ("lslsd_b", "lslsd_b_star")
    assert final["lslsd_b_star"]["mean_deg"] < 15.0
    assert final["lslsd_b"]["mean_deg"] < 15.0
    for name in ("gpomdp_v", "actor_critic_v"):
        assert final[name]["mean_deg"] > 0.5 * s["bias_floor_deg"]["mean"]
        assert final[name]["mean_deg"] > 2 * final["lslsd_b_star"]["mean_deg"]
    lines = (tmp_path / "fig4_3.csv").read_text().splitlines()
    assert len(lines) == 1 + 5 * 4


def test_discount_close_to_one_shrinks_the_bias_floor():
    lo = angle_curves(
        Fig43Config(n_runs=50, steps=2, n_checkpoints=1, estimators=["gpomdp_v"], gamma=0.95)
    )
    hi = angle_curves(
        Fig43Config(n_runs=50, steps=2, n_checkpoints=1, estimators=["gpomdp_v"], gamma=0.999)
    )
    assert hi["bias_floor"].nanmean() < 0.2 * lo["bias_floor"].nanmean()


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"gamma": 1.0}, "gamma"),
        ({"estimators": ["npg"]}, "estimators"),
        ({"n_runs": 0}, "n_runs"),
        ({"steps": -1}, "steps"),
    ],
)
def test_bad_config(kwargs, field):
    with pytest.raises(ValueError, match=field):
        Fig43Config(**kwargs)


def test_entry_point_writes_figure(tmp_path):
    cmd = [
        sys.executable,
        str(ROOT / "trainers" / "fig4_3.py"),
        f"hydra.run.dir={tmp_path}",
        "n_runs=10",
        "steps=30",
        "n_checkpoints=3",
        "estimators=[lslsd_b,gpomdp_v]",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "fig4_3.png").stat().st_size > 10_000
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary["final"]) == {"lslsd_b", "gpomdp_v"}
    bad = subprocess.run([*cmd, "gamma=1.0"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "gamma" in bad.stderr
