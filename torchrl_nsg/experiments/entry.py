"""The Hydra entry point shared by the figure experiments in ``trainers/``."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path

__all__ = ["claim_run_dir", "figure_main", "with_logger"]


def claim_run_dir(out_dir: str | Path, name: str, config: object):
    """Make ``out_dir`` this run's, before any work: it must be writable, no other run may hold
    it (a :class:`~torchrl_nsg._io.RunLock`, returned: release it when done), and it may hold
    only outputs of the same entry point and config — ``run.json`` records the config's hash,
    and a directory written by another config (another seed, learning rate, …) is refused
    instead of silently returning its old results. Each refusal is a ValueError naming
    ``out_dir``."""
    from torchrl_nsg._io import RunLock, atomic_write_json, check_writable, run_hash

    d = check_writable(out_dir)
    lock = RunLock(d).acquire()
    try:
        marker = d / "run.json"
        h = run_hash(config)
        if marker.exists():
            try:
                old = json.loads(marker.read_text())
            except (OSError, ValueError):
                old = {}
            # a directory claimed before defaults were left out of the hash keeps its claim
            legacy = run_hash(config, keep_defaults=True)
            if old.get("entry_point") != name or old.get("config_hash") not in (h, legacy):
                raise ValueError(
                    f"out_dir: {str(d)!r} holds the outputs of another run "
                    f"({old.get('entry_point')}, config hash {old.get('config_hash')}; this one "
                    f"is {name}, {h}); choose another hydra.run.dir or remove it"
                )
        else:
            atomic_write_json(marker, {"entry_point": name, "config_hash": h})
    except BaseException:
        lock.release()
        raise
    return lock


def with_logger(schema: type) -> type:
    """``schema`` with a ``logger`` field (:class:`~torchrl_nsg.config.LoggerConfig`, default
    csv) when it has none, so every entry point takes ``logger.backend=...`` (a subclass: the
    figure's ``run`` sees its own schema's fields, and ``logger`` is not part of the run hash)."""
    import dataclasses

    from torchrl_nsg.config import LoggerConfig

    if any(f.name == "logger" for f in dataclasses.fields(schema)):
        return schema
    return dataclasses.make_dataclass(
        schema.__name__,
        [("logger", LoggerConfig, dataclasses.field(default_factory=LoggerConfig))],
        bases=(schema,),
        namespace={"__doc__": schema.__doc__, "__module__": schema.__module__},
    )


def figure_main(
    name: str,
    schema: type,
    run: Callable[[object, str], dict],
    outputs: str,
    conf_dir: str | Path,
    schema_name: str | None = None,
) -> Callable[[], None]:
    """A Hydra main for ``<conf_dir>/<name>.yaml`` over the dataclass ``schema`` (stored in the
    ConfigStore as ``base_<schema_name>``, default ``base_<name>``; figures that share one
    schema share its name): the config is validated before any work (``config error:``
    and exit code 2 on a bad key or value), the run directory is claimed
    (:func:`claim_run_dir`), then ``run(config, out_dir)`` writes ``outputs`` into Hydra's run
    directory, its summary is printed and, unless ``logger.backend=none``, its numbers are
    logged as scalars (:func:`~torchrl_nsg.config.log_summary`; a schema without
    a ``logger`` field gets one, :func:`with_logger`)."""
    import hydra
    from hydra.core.config_store import ConfigStore
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import DictConfig

    from torchrl_nsg.config import log_summary, make_logger, to_dataclass

    schema = with_logger(schema)
    ConfigStore.instance().store(name=f"base_{schema_name or name}", node=schema)

    @hydra.main(version_base=None, config_path=str(Path(conf_dir).resolve()), config_name=name)
    def main(cfg: DictConfig) -> None:
        try:
            config = to_dataclass(cfg, schema)
        except ValueError as err:
            print(f"config error: {err}", file=sys.stderr)
            sys.exit(2)
        out_dir = HydraConfig.get().runtime.output_dir
        try:
            lock = claim_run_dir(out_dir, name, config)
        except ValueError as err:
            print(f"config error: {err}", file=sys.stderr)
            sys.exit(2)
        try:
            summary = run(config, out_dir)
            logger = make_logger(config.logger, out_dir, name)
            if logger is not None:
                log_summary(logger, summary)
        finally:
            lock.release()
        print(json.dumps(summary, indent=2))
        print(f"\n{outputs} in {out_dir}")

    return main
