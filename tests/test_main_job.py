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


# ----- faults: kill and resume, a concurrent run, a rerun with another config ----------------
_LONG = (
    "~envs.kakade_two_state",
    "envs.random10.steps=150",
    "envs.random10.population=8",
    "checkpoint_every=10",
    "plot=false",
    "logger.backend=none",
)


def _outputs(d: Path) -> tuple[str, dict]:
    summary = json.loads((d / "summary.json").read_text())
    for algos in summary.values():
        for s in algos.values():
            s.pop("wall_time_s")  # the resumed run's wall time is its own
    return (d / "metrics.csv").read_text(), summary


def test_main_job_killed_then_rerun_resumes_to_the_uninterrupted_result(tmp_path):
    """``kill -9`` in the middle of the second pair: no output is left half-written (they are
    written once, at the end), and rerunning the same command resumes from the checkpoints to
    the uninterrupted run's outputs byte for byte (the exact learners are deterministic)."""
    import signal
    import time

    whole, killed = tmp_path / "whole", tmp_path / "killed"
    whole.mkdir()
    killed.mkdir()
    assert _run(whole, *_LONG).returncode == 0
    cmd = [
        sys.executable,
        str(ROOT / "trainers" / "train.py"),
        f"hydra.run.dir={killed}",
        "progress=false",
        *_LONG,
    ]
    proc = subprocess.Popen(cmd, cwd=killed, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    mark = killed / "checkpoints" / "random10__kakade_npg.pt"  # the 2nd pair is under way
    try:
        deadline = time.monotonic() + 240
        while not mark.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert proc.poll() is None, "the run ended before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
        proc.stderr.close()
    assert not (killed / "metrics.csv").exists() and not (killed / "summary.json").exists()
    assert not list(killed.glob("**/*.tmp*"))  # no temporary file survives a kill either
    again = _run(killed, *_LONG)
    assert again.returncode == 0, again.stderr[-3000:]
    assert _outputs(killed) == _outputs(whole)


def test_main_job_refuses_a_directory_another_job_holds(tmp_path):
    """A second job in a run directory that a running job holds (its lock) exits 2 before any
    work; here the holder is this test process, holding the directory's lock."""
    from torchrl_nsg._io import RunLock

    lock = RunLock(tmp_path).acquire()
    try:
        proc = _run(tmp_path, "envs.kakade_two_state.steps=5", "envs.random10.steps=5")
    finally:
        lock.release()
    assert proc.returncode == 2 and "config error: out_dir" in proc.stderr
    assert not (tmp_path / "run.json").exists() and not (tmp_path / "checkpoints").exists()


def test_main_job_rerun_with_another_config_is_refused(tmp_path):
    small = ("envs.kakade_two_state.steps=5", "envs.random10.steps=5", "plot=false")
    first = _run(tmp_path, *small)
    assert first.returncode == 0
    # plot=false: no PNG, and the closing line names only what was written
    assert not (tmp_path / "learning_curves.png").exists()
    assert "metrics.csv, summary.json in" in first.stdout and ".png" not in first.stdout
    before = (tmp_path / "metrics.csv").read_bytes()
    proc = _run(tmp_path, *small, "algos.nsg.lr=0.5")
    assert proc.returncode == 2 and "config error: out_dir" in proc.stderr
    assert (tmp_path / "metrics.csv").read_bytes() == before
    # the same config again resumes from the finished checkpoints: the same outputs
    assert _run(tmp_path, *small).returncode == 0
    assert (tmp_path / "metrics.csv").read_bytes() == before


def test_main_job_sweep_writes_its_table(tmp_path):
    proc = _run(
        tmp_path,
        "envs.random10.steps=5",
        "envs.random10.population=4",
        "envs.random10.n_states=3",
        "sweep_lrs=[0.1,1]",
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = (tmp_path / "sweep.csv").read_text().splitlines()
    assert (
        lines[0] == "env,algo,lr,success_rate,steps_to_success_median,final_normalized_mean,chosen"
    )
    rows = [r.split(",") for r in lines[1:]]
    assert len(rows) == 3 * 2  # random10 only (kakade_two_state is not generated) x 3 algos x 2 α
    for algo in ("pg", "kakade_npg", "nsg"):
        assert sum(int(r[-1]) for r in rows if r[1] == algo) == 1  # one chosen α per algo


def test_two_job_joblib_multirun_of_the_main_job(tmp_path):
    """The shipped local launcher (``hydra/launcher=local``: hydra-joblib-launcher, 2 jobs in
    parallel processes) runs a 2-point sweep of the main job, each job in its own directory
    with its own config (two MDP seeds: different results)."""
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    cmd = [
        sys.executable,
        str(ROOT / "trainers" / "train.py"),
        "-m",
        "hydra/launcher=local",
        f"hydra.sweep.dir={tmp_path}",
        "envs.random10.seed=1,2",
        "~envs.kakade_two_state",
        "envs.random10.steps=5",
        "envs.random10.population=4",
        "plot=false",
        "progress=false",
        "logger.backend=none",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Joblib" in proc.stdout + proc.stderr  # the joblib launcher ran the jobs
    runs = [json.loads((tmp_path / str(k) / "run.json").read_text()) for k in (0, 1)]
    assert runs[0]["config_hash"] != runs[1]["config_hash"]
    finals = [
        json.loads((tmp_path / str(k) / "summary.json").read_text())["random10"]["nsg"]
        for k in (0, 1)
    ]
    assert finals[0]["final_reward_mean"] != finals[1]["final_reward_mean"]
