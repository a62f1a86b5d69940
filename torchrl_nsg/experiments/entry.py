"""The Hydra entry point shared by the figure experiments in ``trainers/``."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path

__all__ = ["figure_main"]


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
    and exit code 2 on a bad key or value), then ``run(config, out_dir)`` writes ``outputs`` into
    Hydra's run directory and its summary is printed."""
    import hydra
    from hydra.core.config_store import ConfigStore
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import DictConfig

    from torchrl_nsg.config import to_dataclass

    ConfigStore.instance().store(name=f"base_{schema_name or name}", node=schema)

    @hydra.main(version_base=None, config_path=str(Path(conf_dir).resolve()), config_name=name)
    def main(cfg: DictConfig) -> None:
        try:
            config = to_dataclass(cfg, schema)
        except ValueError as err:
            print(f"config error: {err}", file=sys.stderr)
            sys.exit(2)
        out_dir = HydraConfig.get().runtime.output_dir
        summary = run(config, out_dir)
        print(json.dumps(summary, indent=2))
        print(f"\n{outputs} in {out_dir}")

    return main
