"""Figure 3.10: extended NTD against NTD on the three-state MDP with an inadequate policy."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_nsg.experiments.fig3_10 import Fig310Config, _grid, run

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_alpha_b_zero_is_ntd(tmp_path):
    """α_b = 0 keeps B̂ ≡ 0: extended NTD is NTD bit for bit under the same seeds, so the
    trajectories coincide and the variance ratio is exactly 1."""
    cfg = Fig310Config(
        steps=120, n_runs=3, n_records=6, alpha_b=0.0, starts=[[0.0, 0.0], [-2.0, 1.0]],
        progress=False, plot=False,
    )  # fmt: skip
    summary = run(cfg, tmp_path)
    assert summary["variance_ratio_extended_over_ntd"] == 1.0
    rows = list(csv.DictReader((tmp_path / "fig3_10.csv").read_text().splitlines()))
    assert len(rows) == 2 * 2 * len(_grid(120, 6))
    ext = [r for r in rows if r["algo"] == "extended_ntd"]
    ntd = [r for r in rows if r["algo"] == "ntd"]
    for a, b in zip(ext, ntd, strict=True):
        assert a["theta1_mean"] == b["theta1_mean"] and a["w2_mean"] == b["w2_mean"]
    # step 0: θ at the starts, R(0) = 32/35 (docs/design.md#three-state-mdp)
    assert float(rows[0]["theta1_mean"]) == 0.0
    assert abs(float(rows[0]["R_mean"]) - 32 / 35) < 1e-6
    assert summary["npg_variance"]["ntd"] > 0


def test_learned_baseline_changes_the_estimates(tmp_path):
    cfg = Fig310Config(
        steps=100, n_runs=2, n_records=4, starts=[[0.0, 0.3]], alpha_b=3e-4, progress=False,
        plot=False,
    )  # fmt: skip
    summary = run(cfg, tmp_path)
    assert summary["variance_ratio_extended_over_ntd"] != 1.0
    assert all(torch.isfinite(torch.tensor(v)) for v in summary["npg_variance"].values())


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"n_runs": 1}, "n_runs"),
        ({"starts": [[0.0]]}, "starts"),
        ({"starts": [[0.0, 99.0]]}, r"starts\[0\]\[1\]"),
        ({"alpha_b": -1.0}, "alpha_b"),
        ({"beta": 1.5}, "beta"),
    ],
)
def test_bad_config(kwargs, field):
    with pytest.raises(ValueError, match=field):
        Fig310Config(**kwargs)


def test_entry_point_writes_figure(tmp_path):
    cmd = [
        sys.executable,
        str(ROOT / "trainers" / "fig3_10.py"),
        f"hydra.run.dir={tmp_path}",
        "steps=40",
        "n_runs=2",
        "n_records=4",
        "n_shade=15",
        "progress=false",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "fig3_10.png").stat().st_size > 10_000
    assert "variance_ratio_extended_over_ntd" in json.loads((tmp_path / "summary.json").read_text())
    bad = subprocess.run([*cmd, "alpha_theta=0"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "alpha_theta" in bad.stderr
