"""Writing outputs so that nothing is lost: atomic files, run locks, config-bound checkpoints.

Every file the package writes (CSV, JSON, PNG, checkpoints) goes through a temporary file in the
same directory and an atomic :func:`os.replace`, so a reader (or a run killed with ``kill -9``)
sees either the old file or the new one, never a truncated one. A run directory is held by a
:class:`RunLock` (an advisory ``flock``, released by the kernel when the process dies), so a
second concurrent run in the same directory is refused instead of interleaving its rows.
Checkpoints carry :func:`config_hash` of the config that produced them; resuming under another
config is refused (see :func:`check_checkpoint`); a run directory is bound to :func:`run_hash`.

This module imports nothing from the rest of the package (it is a base every layer may use).
"""

from __future__ import annotations

import csv
import dataclasses
import errno
import hashlib
import io
import json
import math
import os
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = [
    "RunLock",
    "atomic_save",
    "atomic_savefig",
    "atomic_write_bytes",
    "atomic_write_csv",
    "atomic_write_json",
    "atomic_write_text",
    "check_checkpoint",
    "check_checkpoint_path",
    "check_writable",
    "claim_run_dir",
    "config_hash",
    "load_checkpoint",
    "load_module_state",
    "pyplot",
    "run_hash",
    "save_figure",
]


def load_or_compute(
    path: str | os.PathLike,
    key: str,
    compute: Any,
    *,
    read: bool = True,
    weights_only: bool = True,
) -> tuple[Any, bool]:
    """A finished piece of work kept at ``path``: ``(value, from_file)``. The value saved there
    is returned when the file holds this ``key`` (a text naming everything the value depends on;
    another key, or another layout, is a miss); otherwise ``compute()`` runs and its value is
    saved atomically with the key (parent directories created). ``read=False`` always computes
    (and overwrites)."""
    import torch

    path = Path(path)
    if read and path.exists():
        saved = torch.load(path, weights_only=weights_only)
        if isinstance(saved, dict) and saved.get("key") == key and "value" in saved:
            return saved["value"], True
    value = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_save({"key": key, "value": value}, path)
    return value, False


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and an atomic rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Atomic :func:`atomic_write_bytes` of UTF-8 text."""
    atomic_write_bytes(path, text.encode("utf-8"))


def _json_default(x: Any) -> Any:
    if hasattr(x, "tolist"):
        return x.tolist()
    if hasattr(x, "item"):
        return x.item()
    raise TypeError(f"not JSON serializable: {type(x).__name__}")


def atomic_write_json(path: str | os.PathLike, obj: Any, *, indent: int = 2) -> None:
    """Atomic JSON file (tensors and numpy values as lists/numbers; NaN written as ``NaN``)."""
    atomic_write_text(path, json.dumps(obj, indent=indent, default=_json_default) + "\n")


def atomic_write_csv(
    path: str | os.PathLike, header: Sequence[str], rows: Iterable[Sequence[Any]]
) -> None:
    """Atomic CSV file with a header row."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    atomic_write_text(path, buf.getvalue())


def atomic_save(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save`` through a temporary file and an atomic rename."""
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())


def atomic_savefig(fig: Any, path: str | os.PathLike, **kwargs: Any) -> None:
    """``fig.savefig`` (matplotlib) through a temporary file and an atomic rename."""
    path = Path(path)
    buf = io.BytesIO()
    fig.savefig(buf, format=kwargs.pop("format", path.suffix.lstrip(".") or "png"), **kwargs)
    atomic_write_bytes(path, buf.getvalue())


def _canonical(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _canonical(v) for k, v in sorted(x.items(), key=lambda kv: str(kv[0]))}
    if isinstance(x, (list, tuple)):
        return [_canonical(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return repr(x)
    if hasattr(x, "tolist"):
        return _canonical(x.tolist())
    if isinstance(x, (str, int, float, bool)) or x is None:
        return x
    if hasattr(x, "__dataclass_fields__"):
        return _canonical({k: getattr(x, k) for k in x.__dataclass_fields__})
    return repr(x)


def config_hash(config: Any) -> str:
    """SHA-256 (hex, 16 characters) of a config: a mapping, a dataclass or an OmegaConf object
    (converted with ``OmegaConf.to_container`` when it is one); keys are sorted, so equal
    configs hash equally whatever their key order."""
    return hashlib.sha256(canonical_json(config).encode("utf-8")).hexdigest()[:16]


def canonical_json(config: Any) -> str:
    """The text :func:`config_hash` hashes: compact JSON, keys sorted, tensors as lists."""
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(config, (DictConfig, ListConfig)):
            config = OmegaConf.to_container(config, resolve=True)
    except ImportError:  # pragma: no cover - hydra-core is a dependency
        pass
    return json.dumps(_canonical(config), sort_keys=True, separators=(",", ":"))


#: config fields that change neither a run's numbers nor its outputs' meaning (display, logging,
#: checkpoint cadence) or that only extend it (``steps``, ``episodes``: the figures' own
#: checkpoints refuse a shorter rerun).
NOT_HASHED = (
    "progress",
    "plot",
    "resume",
    "checkpoint_every",
    "steps",
    "episodes",
    "logger",
    "cache_dir",
    "checkpoint_dir",
)


def _off_default(config: Any) -> Any:
    """``config`` with every dataclass field at its default left out, nested dataclasses (also
    inside mappings and lists) reduced the same way; anything else as it is."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        out = {}
        for f in dataclasses.fields(config):
            value = getattr(config, f.name)
            if f.default is not dataclasses.MISSING:
                default = f.default
            elif f.default_factory is not dataclasses.MISSING:
                default = f.default_factory()
            else:  # no default: always hashed
                out[f.name] = _off_default(value)
                continue
            if canonical_json(value) != canonical_json(default):
                out[f.name] = _off_default(value)
        return out
    if isinstance(config, dict):
        return {k: _off_default(v) for k, v in config.items()}
    if isinstance(config, (list, tuple)):
        return [_off_default(v) for v in config]
    return config


def run_hash(config: object, *, keep_defaults: bool = False) -> str:
    """The config hash that binds a run directory and its checkpoints: :data:`NOT_HASHED`
    fields left out (a dataclass or mapping), and so is every dataclass field at its default
    (nested configs too), so that a field added later with a default keeps the hash of every
    run that does not set it. A config with every field off its default hashes as before this
    rule; ``keep_defaults=True`` gives that earlier hash (defaults included) for any config.

    Examples:
        >>> @dataclasses.dataclass
        ... class Config:
        ...     lr: float = 0.1
        ...     progress: bool = True
        >>> run_hash(Config()) == run_hash({}) == run_hash(Config(progress=False))
        True
        >>> run_hash(Config(lr=0.3)) == run_hash({"lr": 0.3, "progress": False})
        True
    """
    if dataclasses.is_dataclass(config):
        config = (
            {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
            if keep_defaults
            else _off_default(config)
        )
    if isinstance(config, dict):
        config = {k: v for k, v in config.items() if k not in NOT_HASHED}
    return config_hash(config)


def pyplot():
    """``matplotlib.pyplot`` on the file-only Agg backend (the figures are written, never
    shown), imported when a figure is drawn, not when its module is."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | os.PathLike, dpi: int = 110) -> None:
    """Atomic PNG of a matplotlib figure, then close it."""
    import matplotlib.pyplot as plt

    atomic_savefig(fig, Path(path), dpi=dpi)
    plt.close(fig)


def check_checkpoint(saved: Mapping[str, Any], config_hash_: str | None, steps: int) -> None:
    """Refuse to resume from a checkpoint written by another config or a longer run.

    ``saved`` is the loaded checkpoint (with ``"config_hash"`` and ``"step"``). A checkpoint
    without a hash (written by an older version) is accepted only when ``config_hash_`` is
    ``None``."""
    have = saved.get("config_hash")
    if config_hash_ is not None and have != config_hash_:
        raise ValueError(
            f"checkpoint_path: the checkpoint was written by another config (hash {have}, this "
            f"run's is {config_hash_}); use another run directory or resume=false to start afresh"
        )
    done = int(saved.get("step", 0))
    if done > steps:
        raise ValueError(
            f"steps: the checkpoint is already at step {done} > steps={steps}; a run cannot be "
            "resumed to a shorter length (use resume=false to start afresh)"
        )


def check_writable(directory: str | os.PathLike, *, name: str = "out_dir") -> Path:
    """Create ``directory`` if needed and check that a file can be written in it (before any
    work); a ``ValueError`` naming ``name`` (default ``out_dir``) otherwise."""
    d = Path(directory)
    try:
        d.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".write-test.", dir=d)
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise ValueError(f"{name}: {str(d)!r} is not writable ({e.strerror})") from None
    return d


def check_checkpoint_path(value: object) -> Path | None:
    """The checkpoint file of a run as a :class:`~pathlib.Path` (``None``: no checkpoints),
    checked before any work: anything but a non-empty path string or ``os.PathLike`` is
    refused, and so is a path that is a directory; the parent directory is created when it
    does not exist (as :func:`check_writable` creates a run directory) and must be writable.
    Every refusal is a ``ValueError`` naming ``checkpoint_path``."""
    if value is None:
        return None
    if not isinstance(value, (str, os.PathLike)) or not os.fspath(value):
        raise ValueError(f"checkpoint_path: expected a file path or None, got {value!r}")
    path = Path(value)
    if path.is_dir():
        raise ValueError(f"checkpoint_path: {str(path)!r} is a directory, not a file path")
    check_writable(path.parent, name="checkpoint_path")
    return path


def load_checkpoint(path: str | os.PathLike, required: Iterable[str]) -> dict[str, Any]:
    """The checkpoint saved at ``path`` (``torch.load``, full unpickling: the runners' own
    files), checked to be a mapping holding the entries ``required``. A file that cannot be
    read (truncated, corrupt, not a checkpoint) or lacks an entry is refused with a
    ``ValueError`` naming ``checkpoint_path`` (delete the file, or resume=False, to start
    afresh)."""
    import torch

    try:
        saved = torch.load(path, weights_only=False)
    except Exception as e:  # any failure to unpickle: a truncated or foreign file
        raise ValueError(
            f"checkpoint_path: {str(path)!r} is not a readable checkpoint, it may be truncated "
            f"or corrupt ({type(e).__name__}: {str(e)[:200]}); delete it or use resume=False "
            "to start afresh"
        ) from None
    if not isinstance(saved, Mapping):
        raise ValueError(
            f"checkpoint_path: {str(path)!r} holds a {type(saved).__name__}, not a checkpoint "
            "of this runner; delete it or use resume=False to start afresh"
        )
    missing = [k for k in required if k not in saved]
    if missing:
        raise ValueError(
            f"checkpoint_path: {str(path)!r} is not a checkpoint of this runner (no entries "
            f"{missing}); delete it or use resume=False to start afresh"
        )
    return dict(saved)


def _shape(x: Any) -> Any:
    return tuple(x.shape) if hasattr(x, "shape") else type(x).__name__


def load_module_state(module: Any, state: Mapping[str, Any], what: str) -> None:
    """``module.load_state_dict(state)``, a mismatch refused with a ``ValueError`` naming
    ``checkpoint_path`` that lists what differs (entries of other shapes, missing or
    unexpected entries); ``what`` names the part of the checkpoint (e.g. ``"loss"``). On a
    refusal the module is left as it was (its state before the attempt is put back)."""
    before = {k: v.clone() if hasattr(v, "clone") else v for k, v in module.state_dict().items()}
    try:
        module.load_state_dict(state)
    except (RuntimeError, ValueError, KeyError) as e:
        module.load_state_dict(before)
        diffs = [
            f"{k}: {_shape(state[k])} in the checkpoint, {_shape(v)} here"
            for k, v in before.items()
            if k in state and _shape(state[k]) != _shape(v)
        ]
        missing = [k for k in before if k not in state]
        unexpected = [k for k in state if k not in before]
        if missing:
            diffs.append(f"missing entries {missing[:5]}")
        if unexpected:
            diffs.append(f"unexpected entries {unexpected[:5]}")
        detail = "; ".join(diffs[:5]) or str(e).strip().splitlines()[-1][:300]
        raise ValueError(
            f"checkpoint_path: the checkpoint's {what} state does not fit this run's "
            f"{type(module).__name__} ({detail}); use another checkpoint path or resume=False "
            "to start afresh"
        ) from None


class RunLock:
    """Exclusive advisory lock on ``directory/.lock`` for the lifetime of a run.

    A second process (or a second lock in this one) on the same directory raises a
    ``ValueError`` naming ``out_dir``; the kernel releases the lock when the holder exits, even
    after ``kill -9``, so a crashed run never leaves a stale lock behind.
    """

    def __init__(self, directory: str | os.PathLike) -> None:
        self.path = Path(directory) / ".lock"
        self._fd: int | None = None

    def acquire(self) -> RunLock:
        import fcntl

        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise ValueError(
                    f"out_dir: {str(self.path.parent)!r} is in use by another run "
                    "(a second concurrent run in one directory is refused)"
                ) from None
            raise
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            import fcntl

            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def claim_run_dir(out_dir: str | os.PathLike, name: str, config: object) -> RunLock:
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
