"""The Hydra main job: composition, validation before work, outputs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from torchrl_nsg.config import register_configs, to_config

ROOT = Path(__file__).resolve().parents[1]
register_configs()


def _compose(overrides=()):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
        return compose(config_name="config", overrides=list(overrides))


def test_default_config_composes_and_validates():
    cfg = to_config(_compose())
    assert set(cfg.envs) == {"kakade_two_state", "random10"}
    assert {a.metric for a in cfg.algos.values()} == {"identity", "kakade", "nsg"}
    assert cfg.envs["random10"].n_states == 10


def test_unknown_keys_fail_before_work():
    with pytest.raises(Exception, match="not_a_field"):
        _compose(["envs.random10.not_a_field=1"])  # struct mode: refused at composition
    for override, name in [
        ("+envs.random10.not_a_field=1", "envs.random10.not_a_field"),
        ("+not_top=3", "not_top"),
        ("+logger.colour=red", "logger.colour"),
    ]:
        with pytest.raises(ValueError, match=name):
            to_config(_compose([override]))


@pytest.mark.parametrize(
    "override,field",
    [
        ("algos.nsg.lr=-0.1", "algo.lr"),
        ("envs.random10.population=0", "env.population"),
        ("algos.pg.metric=hessian", "algo.metric"),
        ("envs.random10.name=nope", "env.name"),
        ("envs.random10.success_threshold=1.5", "env.success_threshold"),
    ],
)
def test_out_of_range_values_are_refused(override, field):
    with pytest.raises(ValueError, match=field):
        to_config(_compose([override]))


def _run(tmp_path, *overrides):
    cmd = [
        sys.executable,
        str(ROOT / "trainers" / "train.py"),
        f"hydra.run.dir={tmp_path}",
        "progress=false",
        *overrides,
    ]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=300)


def test_main_job_small_run_writes_outputs(tmp_path):
    proc = _run(
        tmp_path,
        "envs.kakade_two_state.steps=150",
        "envs.random10.steps=20",
        "envs.random10.population=8",
        "envs.random10.n_states=4",
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "success" in proc.stdout and "kakade_npg" in proc.stdout
    summary = json.loads((tmp_path / "summary.json").read_text())
    two = summary["kakade_two_state"]
    assert two["pg"]["success_rate"] == 0.0  # on the plateau
    assert two["kakade_npg"]["success_rate"] == 1.0 and two["nsg"]["success_rate"] == 1.0
    lines = (tmp_path / "metrics.csv").read_text().splitlines()
    assert lines[0].startswith("env,algo,step")
    assert len(lines) == 1 + 3 * 151 + 3 * 21
    assert (tmp_path / "learning_curves.png").stat().st_size > 10_000


def test_main_job_refuses_bad_value_before_work(tmp_path):
    proc = _run(tmp_path, "algos.nsg.lr=0")
    assert proc.returncode == 2
    assert "algo.lr" in proc.stderr
    assert not (tmp_path / "metrics.csv").exists()


def test_plateau_extent_is_the_discrete_curvature_sum():
    import torch

    from torchrl_nsg.experiments._common import plateau_extent

    curve = torch.tensor([[0.0, 0.0], [0.0, 1.0], [1.0, 1.0], [1.0, 1.0]], dtype=torch.float64)
    # learner 0: 0,0,1,1 -> |1-0+0| + |1-2+0| = 2; learner 1: 0,1,1,1 -> |1-2+0| + |1-2+1| = 1
    assert plateau_extent(curve).tolist() == [2.0, 1.0]
    assert plateau_extent(curve[:2]).tolist() == [0.0, 0.0]


def test_choose_lrs_is_the_argmax():
    """Largest success averaged over envs, then fewest median steps to success, then smaller α."""
    from torchrl_nsg.experiments.metric_comparison import choose_lrs

    def row(algo, lr, succ, med, env="a"):
        return {"env": env, "algo": algo, "lr": lr, "success_rate": succ} | {
            "steps_to_success_median": med
        }

    rows = [
        row("nsg", 0.1, 0.9, 50.0),
        row("nsg", 1.0, 0.9, 20.0),  # same success, faster
        row("nsg", 3.0, 0.8, 5.0),
        row("pg", 1.0, 0.5, 100.0),
        row("pg", 1.0, 0.7, 100.0, env="b"),  # mean .6
        row("pg", 10.0, 0.6, 90.0),
        row("pg", 10.0, 0.6, 90.0, env="b"),  # mean .6, faster
        row("kakade", 0.3, 1.0, 10.0),
        row("kakade", 3.0, 1.0, 10.0),  # full tie: smaller α
    ]
    assert choose_lrs(rows) == {"nsg": 1.0, "pg": 10.0, "kakade": 0.3}


def test_lr_sweep_rows_are_held_out_runs():
    """A sweep row is the run of that α alone on the env drawn with seed + sweep_seed_offset."""
    import dataclasses

    from torchrl_nsg.experiments.metric_comparison import lr_sweep, run_pair

    cfg = to_config(
        _compose(
            [
                "envs.random10.n_states=4",
                "envs.random10.population=6",
                "envs.random10.steps=15",
                "sweep_lrs=[0.3,3.0]",
                "progress=false",
            ]
        )
    )
    rows = lr_sweep(cfg)
    assert {r["env"] for r in rows} == {"random10"}  # the fixed two-state MDP is not swept
    assert len(rows) == 3 * 2
    env = dataclasses.replace(cfg.envs["random10"], seed=cfg.envs["random10"].seed + 1000)
    algo = dataclasses.replace(cfg.algos["nsg"], lr=3.0)
    _, norm, _, s = run_pair(env, algo, cfg)
    mine = next(r for r in rows if r["algo"] == "nsg" and r["lr"] == 3.0)
    assert mine["success_rate"] == s["success_rate"]
    # one population vs a separate run: same arithmetic per learner, rounding-level differences
    assert mine["final_normalized_mean"] == pytest.approx(norm[-1].mean().item(), rel=1e-10)
