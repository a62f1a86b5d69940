"""A replay-free online training loop shared by every experiment (DESIGN.md, layer 5).

Each iteration takes one tensordict from ``data`` (a TorchRL collector yielding ``[*batch, T]``
slices, or nothing for the exact learners), calls the loss, back-propagates the sum of its
``loss_*`` entries, steps the optimizer and calls ``loss.after_step()`` when the loss has one.
Chosen per-learner outputs are recorded every ``record_every`` iterations; the state (loss module
with its critics and statistics, optimizer, records, RNG) is checkpointed atomically every
``checkpoint_every`` iterations and a run resumes from its checkpoint with identical results.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tqdm.auto import tqdm

__all__ = ["atomic_save", "train_online"]


def _loss_sum(out: TensorDictBase) -> torch.Tensor:
    losses = [v for k, v in out.items() if isinstance(k, str) and k.startswith("loss_")]
    if not losses:
        raise ValueError("loss module output has no 'loss_*' entry")
    return torch.stack([loss.sum() for loss in losses]).sum()


def atomic_save(obj: dict, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def train_online(
    loss_module: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    *,
    steps: int,
    data: Iterable[TensorDictBase] | None = None,
    record: Sequence[str] = ("average_reward",),
    record_every: int = 1,
    final_record: bool = True,
    checkpoint_path: str | os.PathLike | None = None,
    checkpoint_every: int = 0,
    logger=None,
    log_every: int = 0,
    log_prefix: str = "",
    progress: bool | tqdm = False,
    desc: str | None = None,
) -> dict[str, torch.Tensor]:
    """Run ``steps`` updates; returns ``{"step": [K], key: [K, *per_learner]}`` for ``record``.

    Args:
        loss_module: a loss whose ``forward(td)`` returns ``loss_*`` entries and the recorded keys.
        optimizer: any torch optimizer over the actor parameters (SGD with lr=α gives
            θ := θ + α·direction for the losses of this package).
        steps: number of updates.
        data: iterable of tensordicts (e.g. ``torchrl.collectors.Collector``); ``None`` feeds empty
            tensordicts (exact learners).
        record: output keys stored per recorded iteration (values are detached and cloned).
        record_every: record iterations ``0, k, 2k, ...``; with ``final_record`` (and no ``data``)
            the outputs after the last update are recorded too (one extra forward, no step).
        checkpoint_path, checkpoint_every: save every ``checkpoint_every`` updates (0: only at the
            end) and resume from ``checkpoint_path`` when it exists.
        logger: a ``torchrl.record.loggers.Logger``; the population mean of each recorded key is
            logged every ``log_every`` updates (0: never) as ``log_prefix + key``.
        progress: show a tqdm bar (or pass one to advance).
    """
    if int(steps) < 0:
        raise ValueError(f"steps: must be >= 0, got {steps!r}")
    if int(record_every) < 1:
        raise ValueError(f"record_every: must be >= 1, got {record_every!r}")
    if int(checkpoint_every) < 0:
        raise ValueError(f"checkpoint_every: must be >= 0, got {checkpoint_every!r}")
    records: dict[str, list[torch.Tensor]] = {k: [] for k in record}
    rec_steps: list[int] = []
    start = 0
    path = Path(checkpoint_path) if checkpoint_path is not None else None
    if path is not None and path.exists():
        state = torch.load(path, weights_only=False)
        loss_module.load_state_dict(state["loss"])
        optimizer.load_state_dict(state["optimizer"])
        records = state["records"]
        rec_steps = state["record_steps"]
        start = state["step"]
        torch.set_rng_state(state["rng"])

    def save(step: int) -> None:
        if path is None:
            return
        atomic_save(
            {
                "step": step,
                "loss": loss_module.state_dict(),
                "optimizer": optimizer.state_dict(),
                "records": records,
                "record_steps": rec_steps,
                "rng": torch.get_rng_state(),
            },
            path,
        )

    def keep(step: int, out: TensorDictBase) -> None:
        rec_steps.append(step)
        for k in record:
            records[k].append(out[k].detach().clone())
        if logger is not None and log_every and step % log_every == 0:
            for k in record:
                logger.log_scalar(log_prefix + k, out[k].double().mean().item(), step=step)

    bar = progress if isinstance(progress, tqdm) else None
    if bar is None and progress:
        bar = tqdm(total=steps, initial=start, desc=desc, leave=False, mininterval=0.5)
    it = iter(data) if data is not None else None
    for step in range(start, steps):
        td = next(it) if it is not None else TensorDict({}, batch_size=[])
        out = loss_module(td)
        if step % record_every == 0:
            keep(step, out)
        optimizer.zero_grad(set_to_none=True)
        _loss_sum(out).backward()
        optimizer.step()
        after = getattr(loss_module, "after_step", None)
        if after is not None:
            after()
        if bar is not None:
            bar.update(1)
        if checkpoint_every and (step + 1) % checkpoint_every == 0:
            save(step + 1)
    save(steps)  # before the final record: a resumed run records step ``steps`` itself
    if final_record and data is None and (not rec_steps or rec_steps[-1] != steps):
        with torch.no_grad():
            keep(steps, loss_module(TensorDict({}, batch_size=[])))
    if bar is not None and not isinstance(progress, tqdm):
        bar.close()
    result = {k: torch.stack(v) if v else torch.empty(0) for k, v in records.items()}
    result["step"] = torch.tensor(rec_steps)
    return result
