"""Nothing is lost: atomic outputs, run directories bound to one config, one run at a time."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_nsg import _io
from torchrl_nsg.experiments.entry import claim_run_dir

ROOT = Path(__file__).resolve().parents[1]


def test_atomic_write_keeps_the_old_file_when_the_write_fails(tmp_path, monkeypatch) -> None:
    """A write interrupted before its rename leaves the previous file intact and no temp."""
    path = tmp_path / "summary.json"
    _io.atomic_write_json(path, {"a": 1})

    def boom(src, dst):
        raise KeyboardInterrupt  # e.g. Ctrl-C between writing and renaming

    monkeypatch.setattr(_io.os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        _io.atomic_write_json(path, {"a": 2, "b": list(range(10_000))})
    assert json.loads(path.read_text()) == {"a": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_atomic_writers_round_trip(tmp_path) -> None:
    _io.atomic_write_csv(tmp_path / "x.csv", ["a", "b"], [[1, 2.5], [3, "z"]])
    assert (tmp_path / "x.csv").read_text() == "a,b\n1,2.5\n3,z\n"
    _io.atomic_save({"t": torch.arange(3)}, tmp_path / "c.pt")
    assert torch.equal(torch.load(tmp_path / "c.pt")["t"], torch.arange(3))
    _io.atomic_write_json(tmp_path / "t.json", {"v": torch.tensor([1.5, 2.0])})
    assert json.loads((tmp_path / "t.json").read_text()) == {"v": [1.5, 2.0]}


def test_config_hash_is_order_free_and_value_sensitive() -> None:
    a = _io.config_hash({"lr": 0.1, "seed": 0, "nested": {"x": [1, 2]}})
    assert a == _io.config_hash({"nested": {"x": [1, 2]}, "seed": 0, "lr": 0.1})
    assert a != _io.config_hash({"lr": 0.1, "seed": 1, "nested": {"x": [1, 2]}})
    assert len(a) == 16


def test_run_dir_refuses_another_config_and_a_concurrent_run(tmp_path) -> None:
    lock = claim_run_dir(tmp_path, "fig", {"seed": 0})
    # a second run in the same directory while the first holds it
    with pytest.raises(ValueError, match=r"^out_dir: .*in use by another run"):
        claim_run_dir(tmp_path, "fig", {"seed": 0})
    lock.release()
    # the same config may come back (its own checkpoints resume it) ...
    claim_run_dir(tmp_path, "fig", {"seed": 0}).release()
    # ... another config, or another entry point, may not
    with pytest.raises(ValueError, match=r"^out_dir: .*another run"):
        claim_run_dir(tmp_path, "fig", {"seed": 1})
    with pytest.raises(ValueError, match=r"^out_dir: .*another run"):
        claim_run_dir(tmp_path, "other_fig", {"seed": 0})
    # the refusals released their locks: the directory is free again
    claim_run_dir(tmp_path, "fig", {"seed": 0}).release()


def test_run_hash_leaves_out_fields_at_their_default(tmp_path) -> None:
    """A field added with a default keeps the hash of every config that does not set it (also
    inside a nested config); a config with every field set hashes as it did with the defaults
    included; a run directory claimed under that earlier hash is still this config's."""
    import dataclasses

    from torchrl_nsg.experiments._common import run_hash

    @dataclasses.dataclass
    class Inner:
        a: int = 1

    @dataclasses.dataclass
    class Old:
        lr: float = 0.1
        inner: dict = dataclasses.field(default_factory=lambda: {"x": Inner()})
        progress: bool = True

    @dataclasses.dataclass
    class InnerNew(Inner):
        b: float = 2.0

    @dataclasses.dataclass
    class New(Old):
        new: str = "off"
        inner: dict = dataclasses.field(default_factory=lambda: {"x": InnerNew()})

    set_all = {"lr": 0.3, "inner": {"x": {"a": 5}}}
    assert run_hash(Old()) == run_hash(New()) == run_hash({}) != run_hash(set_all)
    old = Old(lr=0.3, inner={"x": Inner(a=5)})
    assert run_hash(old) == run_hash(New(lr=0.3, inner={"x": InnerNew(a=5)})) == run_hash(set_all)
    assert run_hash(New(new="on")) != run_hash(New())
    assert run_hash(Old(), keep_defaults=True) == run_hash({"lr": 0.1, "inner": {"x": {"a": 1}}})
    marker = tmp_path / "run.json"
    marker.write_text(
        json.dumps({"entry_point": "fig", "config_hash": run_hash(Old(), keep_defaults=True)})
    )
    claim_run_dir(tmp_path, "fig", Old()).release()
    with pytest.raises(ValueError, match=r"^out_dir: .*another run"):
        claim_run_dir(tmp_path, "fig", Old(lr=0.2))


def test_run_dir_lock_dies_with_its_process(tmp_path) -> None:
    """``kill -9`` of the holder frees the directory (a kernel flock, no stale lock file)."""
    code = (
        "import sys, time; from torchrl_nsg._io import RunLock; "
        f"RunLock({str(tmp_path)!r}).acquire(); print('held', flush=True); time.sleep(60)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        with pytest.raises(ValueError, match=r"^out_dir: .*in use"):
            _io.RunLock(tmp_path).acquire()
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
    _io.RunLock(tmp_path).acquire().release()


def test_unwritable_out_dir_is_refused_before_any_work(tmp_path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(ValueError, match=r"^out_dir: .*not writable"):
        _io.check_writable(blocker / "run")


def test_entry_point_rerun_with_another_config_exits_2(tmp_path) -> None:
    """The user-level fault: a figure rerun in a finished run directory with another seed is
    refused (exit code 2, ``config error: out_dir``) instead of returning the old results."""
    base = [
        sys.executable,
        str(ROOT / "trainers" / "fig5_1.py"),
        f"hydra.run.dir={tmp_path}",
        "n_centres=2",
        "n_shade=5",
        "plot=false",
    ]
    env = {**os.environ, "HYDRA_FULL_ERROR": "1"}
    first = subprocess.run(base, capture_output=True, text=True, env=env, timeout=600)
    assert first.returncode == 0, first.stderr
    summary = (tmp_path / "summary.json").read_text()
    second = subprocess.run(
        [*base, "theta_min=-3.0"], capture_output=True, text=True, env=env, timeout=600
    )
    assert second.returncode == 2
    assert "config error: out_dir:" in second.stderr
    assert (tmp_path / "summary.json").read_text() == summary  # untouched


def test_figure_entry_point_logs_its_summary_through_the_logger(tmp_path) -> None:
    """Every entry point takes ``logger.backend`` (torchrl's ``get_logger``); a figure logs
    each number of its summary as a scalar: the CSV logger's file holds the summary's value."""
    cmd = [
        sys.executable,
        str(ROOT / "trainers" / "fig5_1.py"),
        f"hydra.run.dir={tmp_path}",
        "n_centres=2",
        "n_shade=5",
        "plot=false",
        "logger.backend=csv",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    logged = sorted((tmp_path / "logs" / "fig5_1" / "scalars").rglob("*.csv"))
    assert logged, "no scalar was logged"

    def leaves(node, path):
        if isinstance(node, dict):
            for k, v in node.items():
                yield from leaves(v, [*path, k])
        elif isinstance(node, (int, float)) and not isinstance(node, bool):
            yield path, float(node)

    numbers = dict((tuple(p), v) for p, v in leaves(summary, []))
    assert len(logged) == len(numbers)
    for f in logged:
        key = f.relative_to(tmp_path / "logs" / "fig5_1" / "scalars" / "summary").with_suffix("")
        step, value = f.read_text().strip().split(",")
        assert int(step) == 0 and float(value) == numbers[key.parts]
    bad = subprocess.run([*cmd[:-1], "logger.backend=stdout"], capture_output=True, text=True)
    assert bad.returncode == 2 and "logger.backend" in bad.stderr


def test_tensorboard_backend_logs_the_same_scalars(tmp_path) -> None:
    """``logger.backend=tensorboard`` (the ``loggers`` extra): the event file holds each logged
    scalar (skipped where tensorboard is not installed)."""
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from torchrl_nsg.config import LoggerConfig
    from torchrl_nsg.experiments._common import log_summary, make_logger

    logger = make_logger(LoggerConfig(backend="tensorboard"), tmp_path, "demo")
    n = log_summary(logger, {"a": {"b": 0.25, "flag": True, "nan": float("nan")}, "c": 3})
    logger.experiment.flush()
    assert n == 2  # booleans and non-finite numbers are not logged
    (events,) = (tmp_path / "logs").rglob("events*")
    acc = EventAccumulator(str(events))
    acc.Reload()
    assert sorted(acc.Tags()["scalars"]) == ["summary/a/b", "summary/c"]
    assert acc.Scalars("summary/a/b")[0].value == 0.25
