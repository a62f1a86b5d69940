"""The replay-free online training loop every experiment runs on (docs/design.md, layer 5).

Two faces of one loop:

* :func:`run_online` — the per-step path. Each step: ``policy.sample_with_score`` (a ~ π(·|s)
  and ψ in one pass), ``env.step_tensors`` (no TensorDict), ``loss.step`` (the estimator's
  recursion, :mod:`torchrl_nsg.objectives.common`), ``loss.end_slice``, and θ := θ + α·direction
  written in place (no autograd, no optimizer), with α one number or one per learner. A learner
  whose direction is not finite takes no step and is flagged ``diverged`` (the others go on).
* :func:`train_online` — the TorchRL path: one tensordict per iteration from ``data`` (a
  ``torchrl.collectors.Collector`` yielding ``[*batch, T]`` slices, or nothing for the exact
  learners), the loss's ``loss_*`` entries back-propagated, the optimizer stepped.

With the actor held fixed within a slice, T = 1 slices and the same seeds, both give the same
numbers (tests/test_run_online.py). Both record chosen outputs every ``record_every`` steps and
checkpoint atomically every ``checkpoint_every`` steps; a checkpoint carries the hash of the
config that produced it (``config``) and is refused by a run of another config or a shorter one
(``resume=False`` starts afresh instead). :func:`run_online` also saves the env's chain states and
generators (``env.get_run_state()``), the policy's generator and the current observation, so a
killed and resumed run equals the uninterrupted one bit for bit.
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tqdm.auto import tqdm

from torchrl_nsg._io import (
    atomic_save,
    check_checkpoint,
    check_checkpoint_path,
    config_hash,
    load_checkpoint,
    load_module_state,
)
from torchrl_nsg._validation import check_in_range, check_int, check_positive, tensordict_entry
from torchrl_nsg.modules.score_policy import ScorePolicy
from torchrl_nsg.objectives.common import StreamingLoss, Transition

__all__ = [
    "ContinuingChains",
    "PopulationSGD",
    "StopRun",
    "atomic_save",
    "run_online",
    "threads",
    "train_online",
]


@contextlib.contextmanager
def threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads, restoring the previous number after
    (``None``: leave the setting alone). Small population tensors gain nothing from more threads
    than one; they only add synchronisation.

    Example:
        >>> import torch
        >>> from torchrl_nsg.training import threads
        >>> before = torch.get_num_threads()
        >>> with threads(1):
        ...     torch.get_num_threads()
        1
        >>> torch.get_num_threads() == before
        True
    """
    if n is None:
        yield
        return
    n = check_int("num_threads", n, 1, strict=False)
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class PopulationSGD(torch.optim.Optimizer):
    """Plain SGD, θ := θ − lr·∇, with one learning rate per learner: ``lr[*pop]`` broadcast over
    the trailing parameter dim (so a grid of step sizes is one population)."""

    def __init__(self, params, lr: torch.Tensor) -> None:
        super().__init__(params, {"lr": lr})

    @torch.no_grad()
    def step(self, closure=None):
        for group in self.param_groups:
            for p in group["params"]:
                if p.grad is not None:
                    p.sub_(group["lr"].to(p.dtype).unsqueeze(-1) * p.grad)


def _loss_sum(out: TensorDictBase) -> torch.Tensor:
    losses = [v for k, v in out.items() if isinstance(k, str) and k.startswith("loss_")]
    if not losses:
        raise ValueError("loss module output has no 'loss_*' entry")
    return torch.stack([loss.sum() for loss in losses]).sum()


#: the entries every checkpoint of :func:`train_online` holds.
_TRAIN_ENTRIES = ("step", "loss", "optimizer", "records", "record_steps", "rng")
#: the entries every checkpoint of :func:`run_online` holds.
_RUN_ENTRIES = (
    "step", "loss", "env", "observation", "records", "record_steps", "diverged", "alpha_live",
    "rng",
)  # fmt: skip


def _check_population(saved: torch.Size | None, here: torch.Size | None) -> None:
    """Refuse a checkpoint of another population shape (``None``: not known), naming
    ``checkpoint_path``, before any of it is loaded."""
    if saved is not None and here is not None and tuple(saved) != tuple(here):
        raise ValueError(
            f"checkpoint_path: the checkpoint holds a population of shape {tuple(saved)}, "
            f"this run's has shape {tuple(here)}; use another checkpoint path or resume=False "
            "to start afresh"
        )


def _saved_population(loss_state: Mapping[str, Any], module: torch.nn.Module) -> torch.Size | None:
    """The population shape of a saved loss state: the leading dims of its actor's
    ``actor_network.theta`` (``None`` when the module has no such actor or entry)."""
    actor = getattr(module, "actor_network", None)
    pop = getattr(actor, "population_shape", None)
    theta = loss_state.get("actor_network.theta") if isinstance(loss_state, Mapping) else None
    if pop is None or not torch.is_tensor(theta) or theta.ndim < 1:
        return None
    return theta.shape[:-1]


class _Records:
    """What a run records: the recorded steps, one list of values per name (each detached and
    cloned when taken; a checkpoint holds both lists as ``records`` and ``record_steps``), and
    the population mean of every value logged at the steps that are multiples of ``log_every``
    (0: never) as ``log_prefix + name``."""

    def __init__(self, names: Iterable[str], logger, log_every: int, log_prefix: str) -> None:
        self.values: dict[str, list[torch.Tensor]] = {k: [] for k in names}
        self.steps: list[int] = []
        self.logger, self.log_every, self.log_prefix = logger, log_every, log_prefix

    def log(self, step: int) -> bool:
        """Whether step ``step`` is logged."""
        return bool(self.logger is not None and self.log_every and step % self.log_every == 0)

    def add(self, step: int, values: Iterable[tuple[str, torch.Tensor]]) -> None:
        """Record the ``(name, value)`` pairs of step ``step``, each cloned as it comes."""
        self.steps.append(step)
        log = self.log(step)
        for k, v in values:
            v = v.detach().clone()
            self.values[k].append(v)
            if log:
                self.logger.log_scalar(self.log_prefix + k, v.double().mean().item(), step=step)

    def state(self) -> dict[str, Any]:
        return {"records": self.values, "record_steps": self.steps}

    def load(self, state: Mapping[str, Any]) -> None:
        self.values, self.steps = state["records"], state["record_steps"]

    def result(self) -> dict[str, torch.Tensor]:
        """``{"step": [K], name: [K, ...]}`` (an empty tensor for a name never recorded)."""
        out = {k: torch.stack(v) if v else torch.empty(0) for k, v in self.values.items()}
        out["step"] = torch.tensor(self.steps)
        return out


def _progress_bar(progress: bool | tqdm, steps: int, start: int, desc: str | None) -> tqdm | None:
    """The bar a run advances: ``progress`` itself when it is a tqdm bar, a new one (closed by
    the run) when it is true, none otherwise."""
    if isinstance(progress, tqdm):
        return progress
    if not progress:
        return None
    return tqdm(total=steps, initial=start, desc=desc, leave=False, mininterval=0.5)


def _resume_train(
    path,
    chash: str | None,
    steps: int,
    loss_module,
    optimizer,
    data,
    records: _Records,
    scheduler,
    episodes: _Episodes | None,
) -> int:
    """Load :func:`train_online`'s checkpoint at ``path`` into the loss, the optimizer (and its
    ``scheduler``), a restorable ``data`` stream, ``records``, ``episodes`` and torch's RNG
    (each refused with a ValueError when it does not fit); returns the step it holds."""
    restorable = data is not None and hasattr(data, "set_run_state")
    extra = (
        *(("data",) if restorable else ()),
        *(("scheduler",) if scheduler is not None else ()),
        *(("episodes",) if episodes is not None else ()),
    )
    state = load_checkpoint(path, (*_TRAIN_ENTRIES, *extra))
    check_checkpoint(state, chash, steps)
    if data is not None and not restorable:
        raise ValueError(
            "data: a run fed by a data stream that cannot be restored (no set_run_state) "
            "cannot resume from a checkpoint; use run_online, or resume=False"
        )
    pop = getattr(getattr(loss_module, "actor_network", None), "population_shape", None)
    _check_population(_saved_population(state["loss"], loss_module), pop)
    load_module_state(loss_module, state["loss"], "loss")
    try:
        optimizer.load_state_dict(state["optimizer"])
    except (RuntimeError, ValueError, KeyError) as e:
        raise ValueError(
            f"checkpoint_path: the checkpoint's optimizer state does not fit this run's "
            f"{type(optimizer).__name__} ({e}); use another checkpoint path or resume=False"
        ) from None
    if scheduler is not None:
        scheduler.load_state_dict(state["scheduler"])
    if restorable:
        data.set_run_state(state["data"])
    records.load(state)
    if episodes is not None:
        episodes.load(state)
    torch.set_rng_state(state["rng"])
    return state["step"]


class _Episodes:
    """The episodes a collector's batches finish: the frames run so far and, per finished
    episode, the frames at its end and its return (``("next", "episode_reward")``, e.g. of
    TorchRL's ``RewardSum``). A batch ``[*envs, T]`` of N envs has run ``N·(t + 1)`` frames by
    its step t; the episodes ending there are counted in time order, then env order."""

    def __init__(self) -> None:
        self.frames, self.ends, self.returns = 0, [], []

    def add(self, td: TensorDictBase) -> torch.Tensor | None:
        """Count the batch ``td``; returns the returns of the episodes it finished (or None)."""
        n = td.numel()
        T = td.shape[-1] if td.ndim else 1
        n_envs = n // T
        done = tensordict_entry(td, ("next", "done")).reshape(n_envs, T)
        ret = None
        if done.any():
            env_i, t = done.nonzero().unbind(-1)
            order = torch.argsort(t * n_envs + env_i)  # time order, then env order
            self.ends.extend((self.frames + (t[order] + 1) * n_envs).tolist())
            rets = tensordict_entry(td, ("next", "episode_reward")).reshape(n_envs, T)[env_i, t]
            ret = rets[order]
            self.returns.extend(ret.tolist())
        self.frames += n
        return ret

    def state(self) -> dict[str, Any]:
        return {"episodes": {"frames": self.frames, "ends": self.ends, "returns": self.returns}}

    def load(self, state: Mapping[str, Any]) -> None:
        e = state["episodes"]
        self.frames, self.ends, self.returns = e["frames"], list(e["ends"]), list(e["returns"])

    def result(self) -> dict[str, torch.Tensor]:
        return {
            "frames": torch.tensor(self.frames),
            "episode_frames": torch.tensor(self.ends, dtype=torch.long),
            "episode_returns": torch.tensor(self.returns, dtype=torch.float64),
        }


def _update(
    loss_module: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    td: TensorDictBase,
    *,
    epochs: int,
    minibatches: int | None,
    advantage: Callable[[TensorDictBase], Any] | None,
    max_grad_norm: float | None,
    params: list[torch.Tensor],
    keep: Callable[[TensorDictBase], None],
) -> None:
    """One update on ``td``: ``epochs`` passes, each first writing ``advantage(td)`` (no grad)
    and then, per part (``td`` itself, or with ``minibatches = k`` the flattened batch permuted
    by ``torch.randperm`` and cut into k equal parts), forward, backward of the ``loss_*``
    entries, gradient-norm clipping of ``params`` (the optimizer's), optimizer step. ``keep``
    sees the last part's output before its backward (and the parameters' step)."""
    for epoch in range(epochs):
        if advantage is not None:
            with torch.no_grad():
                advantage(td)
        if minibatches is None:
            parts: Iterable[TensorDictBase] = (td,)
        else:
            flat = td.reshape(-1)
            n = flat.numel()
            size = n // minibatches
            perm = torch.randperm(n)
            parts = (flat[perm[k * size : (k + 1) * size]] for k in range(minibatches))
        last = minibatches or 1
        for k, part in enumerate(parts):
            out = loss_module(part)
            if epoch == epochs - 1 and k == last - 1:
                keep(out)
            optimizer.zero_grad(set_to_none=True)
            _loss_sum(out).backward()
            if max_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
            optimizer.step()


def _recorded(out: TensorDictBase, key: str, optimizer: torch.optim.Optimizer) -> torch.Tensor:
    """``out[key]``; ``"lr"`` (when the loss has no such output) is the step size of the first
    parameter group."""
    if key == "lr" and "lr" not in out.keys():
        return torch.as_tensor(optimizer.param_groups[0]["lr"], dtype=torch.float64)
    return out[key]


def _check_train_args(kw: Mapping[str, Any], data) -> tuple:
    """:func:`train_online`'s checks of its plain arguments, in the order a bad call meets them;
    returns ``steps, record_every, checkpoint_every, log_every, epochs, minibatches,
    max_grad_norm`` as checked."""
    steps = check_int("steps", kw["steps"], 0, strict=False)
    record_every = check_int("record_every", kw["record_every"], 1, strict=False)
    checkpoint_every = check_int("checkpoint_every", kw["checkpoint_every"], 0, strict=False)
    log_every = check_int("log_every", kw["log_every"], 0, strict=False)
    epochs = check_int("epochs", kw["epochs"], 1, strict=False)
    minibatches, max_grad_norm = kw["minibatches"], kw["max_grad_norm"]
    if minibatches is not None:
        minibatches = check_int("minibatches", minibatches, 1, strict=False)
    if max_grad_norm is not None:
        max_grad_norm = check_positive("max_grad_norm", max_grad_norm)
    if kw["episodes"] and data is None:
        raise ValueError("episodes: counting episodes needs a data stream (data=None)")
    return steps, record_every, checkpoint_every, log_every, epochs, minibatches, max_grad_norm


class _TrainRun:
    """One call of :func:`train_online` after its checks: the state a checkpoint holds (the
    loss, the optimizer and its scheduler, a restorable ``data`` stream, the records, the
    episodes counted), the resume, the update of one batch with the hooks after it, and the
    loop."""

    def __init__(self, loss_module, optimizer, data, kw: dict[str, Any]) -> None:
        (self.steps, self.record_every, self.checkpoint_every, log_every, self.epochs,
         self.minibatches, self.max_grad_norm) = _check_train_args(kw, data)  # fmt: skip
        self.path = check_checkpoint_path(kw["checkpoint_path"])  # last: creates a directory
        self.loss, self.optimizer, self.data = loss_module, optimizer, data
        self.record, self.scheduler, self.advantage = kw["record"], kw["scheduler"], kw["advantage"]
        self.stop_nonfinite = kw["stop_nonfinite"]
        self.records = _Records(self.record, kw["logger"], log_every, kw["log_prefix"])
        self.episodes = _Episodes() if kw["episodes"] else None
        self.chash = None if kw["config"] is None else config_hash(kw["config"])
        self.restorable = data is not None and hasattr(data, "set_run_state")
        self.start = 0

    def resume(self) -> None:
        """Load the checkpoint at ``path`` (:func:`_resume_train`)."""
        self.start = _resume_train(
            self.path, self.chash, self.steps, self.loss, self.optimizer, self.data,
            self.records, self.scheduler, self.episodes,
        )  # fmt: skip

    def save(self, step: int) -> None:
        """Checkpoint the run after ``step`` updates (nothing without ``checkpoint_path``)."""
        if self.path is None:
            return
        data, scheduler, episodes = self.data, self.scheduler, self.episodes
        atomic_save(
            {
                "step": step,
                "loss": self.loss.state_dict(),
                "optimizer": self.optimizer.state_dict(),
                **self.records.state(),
                "rng": torch.get_rng_state(),
                "config_hash": self.chash,
                **({"data": data.get_run_state()} if self.restorable else {}),
                **({"scheduler": scheduler.state_dict()} if scheduler is not None else {}),
                **(episodes.state() if episodes is not None else {}),
            },
            self.path,
        )

    def keep(self, step: int, out: TensorDictBase) -> None:
        """Record the ``record`` keys of the output ``out`` at ``step``."""
        self.records.add(step, ((k, _recorded(out, k, self.optimizer)) for k in self.record))

    def batch(self, step: int, td: TensorDictBase, params: list[torch.Tensor]) -> None:
        """Update ``step`` on the batch ``td``: count its episodes, :func:`_update` (recording
        at a record step), log the return of the episodes it finished."""
        finished = self.episodes.add(td) if self.episodes is not None else None
        recorded = step % self.record_every == 0

        def keep(out: TensorDictBase) -> None:
            if recorded:
                self.keep(step, out)

        _update(
            self.loss,
            self.optimizer,
            td,
            epochs=self.epochs,
            minibatches=self.minibatches,
            advantage=self.advantage,
            max_grad_norm=self.max_grad_norm,
            params=params,
            keep=keep,
        )
        records = self.records
        if finished is not None and recorded and records.log(step):
            name = records.log_prefix + "episode_return"
            records.logger.log_scalar(name, finished.mean().item(), step=step)

    def run(
        self, resume: bool, final_record: bool, progress: bool | tqdm, desc: str | None
    ) -> dict[str, Any]:
        """The resume (where a checkpoint exists and ``resume``), the updates (with a progress
        bar), the last checkpoint and record; the result."""
        if self.path is not None and self.path.exists() and resume:
            self.resume()
        bar = _progress_bar(progress, self.steps, self.start, desc)
        try:
            stopped = self.loop(bar)
            if stopped is None:
                self.save(self.steps)  # before the final record: a resumed run records it
            steps, records = self.steps, self.records
            if final_record and self.data is None and records.steps[-1:] != [steps]:
                with torch.no_grad():
                    self.keep(steps, self.loss(TensorDict({}, batch_size=[])))
        finally:
            if bar is not None and not isinstance(progress, tqdm):
                bar.close()
        result = records.result()
        if self.episodes is not None:
            result.update(self.episodes.result())
        if stopped is not None:
            result["stopped_at"] = torch.tensor(stopped)
        return result

    def loop(self, bar: tqdm | None) -> int | None:
        """Updates ``start … steps − 1``, each followed by the loss's ``after_step`` and
        ``reset_gain_diagnostics``, the scheduler's step and the stream's
        ``update_policy_weights_`` (those there are), and the checkpoints between them; returns
        the number of updates made when ``stop_nonfinite`` stopped the run (else ``None``)."""
        loss, data, steps, every = self.loss, self.data, self.steps, self.checkpoint_every
        hooks = [
            getattr(loss, "after_step", None),
            getattr(loss, "reset_gain_diagnostics", None),
            self.scheduler.step if self.scheduler is not None else None,
            getattr(data, "update_policy_weights_", None),
        ]
        hooks = [h for h in hooks if h is not None]
        params = [p for g in self.optimizer.param_groups for p in g["params"]]
        it = iter(data) if data is not None else None
        for step in range(self.start, steps):
            td = next(it) if it is not None else TensorDict({}, batch_size=[])
            self.batch(step, td, params)
            for hook in hooks:
                hook()
            if bar is not None:
                bar.update(1)
            if self.stop_nonfinite and not all(bool(torch.isfinite(p).all()) for p in params):
                return step + 1
            if every and (step + 1) % every == 0:
                self.save(step + 1)
        return None


def train_online(
    loss_module: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    *,
    steps: int,
    data: Iterable[TensorDictBase] | None = None,
    record: Sequence[str] = ("average_reward",),
    record_every: int = 1,
    final_record: bool = True,
    epochs: int = 1,
    minibatches: int | None = None,
    advantage: Callable[[TensorDictBase], Any] | None = None,
    max_grad_norm: float | None = None,
    scheduler: torch.optim.lr_scheduler.LRScheduler | None = None,
    episodes: bool = False,
    stop_nonfinite: bool = False,
    checkpoint_path: str | os.PathLike | None = None,
    checkpoint_every: int = 0,
    logger=None,
    log_every: int = 0,
    log_prefix: str = "",
    progress: bool | tqdm = False,
    desc: str | None = None,
    config: Any = None,
    resume: bool = True,
) -> dict[str, torch.Tensor]:
    """Run ``steps`` updates; returns ``{"step": [K], key: [K, *per_learner]}`` for ``record``.

    Args:
        loss_module: a loss whose ``forward(td)`` returns ``loss_*`` entries and the recorded keys;
            its ``after_step`` (e.g. a projection of θ) and ``reset_gain_diagnostics`` (so a
            streaming loss's ``gain_peak`` and ``capped_share`` are those of one update) are
            called after every update where it has them.
        optimizer: any torch optimizer over the actor parameters (SGD with lr=α gives
            θ := θ + α·direction for the losses of this package).
        steps: number of updates.
        data: iterable of tensordicts (e.g. ``torchrl.collectors.Collector``); ``None`` feeds empty
            tensordicts (exact learners). A stream with ``update_policy_weights_`` (a
            collector) has it called after every update.
        record: output keys stored per recorded iteration (values are detached and cloned);
            ``"lr"`` records the first parameter group's step size of the update.
        record_every: record iterations ``0, k, 2k, ...``; with ``final_record`` (and no ``data``)
            the outputs after the last update are recorded too (one extra forward, no step).
        epochs, minibatches, advantage, max_grad_norm: the update of one batch (TorchRL's
            A2C/PPO layout): ``epochs`` passes, each writing ``advantage(td)`` first (e.g. a
            ``torchrl.objectives.value.GAE``) and then stepping once on ``td`` (``minibatches``
            None: the batch as it comes, e.g. a ``[N, T]`` slice of N chains for a streaming
            loss) or on each of ``minibatches`` parts of the flattened batch, permuted afresh
            every epoch; the gradient norm clipped at ``max_grad_norm``. The defaults are one
            forward, backward and step per batch.
        scheduler: a learning-rate scheduler stepped after every update (e.g. CleanRL's linear
            annealing, ``LambdaLR(optimizer, lambda k: 1 - k / steps)``).
        episodes: count the episodes the batches finish (``("next", "done")``,
            ``("next", "episode_reward")``): the result gains ``frames`` (0-d),
            ``episode_frames [E]`` (frames run at each episode's end) and ``episode_returns
            [E]``, and the logger ``log_prefix + "episode_return"`` (the mean of those an
            update's batch finished).
        stop_nonfinite: stop the run after an update that leaves a parameter of the optimizer
            non-finite; the result then holds ``stopped_at`` (the number of updates made).
        checkpoint_path, checkpoint_every: save every ``checkpoint_every`` updates (0: only at the
            end) and resume from ``checkpoint_path`` when it exists. A ``data`` stream (a
            collector) cannot be rewound: resuming a run fed by ``data`` is refused unless it has
            ``set_run_state``/``get_run_state`` (its state is then checkpointed too); use
            :func:`run_online` for resumable per-step runs.
        logger: a ``torchrl.record.loggers.Logger``; the population mean of each recorded key is
            logged every ``log_every`` updates (0: never) as ``log_prefix + key``.
        progress: show a tqdm bar (or pass one to advance).
        config: the config of the run (any mapping/dataclass/OmegaConf object); its
            :func:`~torchrl_nsg._io.config_hash` is stored in the checkpoint and a checkpoint of
            another config is refused.
        resume: resume from an existing checkpoint (``False``: start afresh, overwriting it).

    Refused before any work, with a ValueError naming the argument: ``steps``,
    ``record_every``, ``checkpoint_every``, ``log_every``, ``epochs`` and ``minibatches`` that
    are not integers (``2.5``, ``"10"``, bools) or out of range; a ``max_grad_norm`` that is not
    positive; ``episodes`` without ``data``; a ``checkpoint_path`` that is not a path, is a
    directory or lies in a directory that cannot be created or written (a missing directory
    is created); and, when resuming, a checkpoint that cannot be read (truncated, corrupt, not
    one of this runner), of another config, of a longer run, of another population shape, or
    whose loss or optimizer state does not fit (what differs is named; ``checkpoint_path``).

    Example (a TorchRL collector, PPO's update):
        >>> import torch
        >>> from torchrl.collectors import Collector
        >>> from torchrl.envs import GymEnv, RewardSum, TransformedEnv
        >>> from torchrl.modules import MLP, ProbabilisticActor, ValueOperator
        >>> from torchrl.objectives import ClipPPOLoss
        >>> from torchrl.objectives.value import GAE
        >>> from tensordict.nn import TensorDictModule
        >>> from torch.distributions import Categorical
        >>> from torchrl_nsg.training import train_online
        >>> env = TransformedEnv(GymEnv("CartPole-v1", categorical_action_encoding=True),
        ...                      RewardSum())
        >>> _ = env.set_seed(0); _ = torch.manual_seed(0)
        >>> net = TensorDictModule(MLP(in_features=4, out_features=2, num_cells=[16]),
        ...                        in_keys=["observation"], out_keys=["logits"])
        >>> actor = ProbabilisticActor(net, in_keys=["logits"], distribution_class=Categorical,
        ...                            return_log_prob=True)
        >>> value = ValueOperator(MLP(in_features=4, out_features=1, num_cells=[16]),
        ...                       in_keys=["observation"])
        >>> loss = ClipPPOLoss(actor, value)
        >>> opt = torch.optim.Adam(loss.parameters(), lr=1e-3)
        >>> data = Collector(env, actor, frames_per_batch=64, total_frames=128,
        ...                  auto_register_policy_transforms=False)
        >>> out = train_online(loss, opt, steps=2, data=data, record=("loss_objective",),
        ...                    epochs=2, minibatches=4, advantage=GAE(gamma=0.99, lmbda=0.95,
        ...                    value_network=value), max_grad_norm=0.5, episodes=True)
        >>> data.shutdown()
        >>> int(out["frames"]), out["loss_objective"].shape
        (128, torch.Size([2]))
    """
    kw = dict(
        steps=steps, record=record, record_every=record_every, epochs=epochs,
        minibatches=minibatches, advantage=advantage, max_grad_norm=max_grad_norm,
        scheduler=scheduler, episodes=episodes, stop_nonfinite=stop_nonfinite,
        checkpoint_path=checkpoint_path, checkpoint_every=checkpoint_every, logger=logger,
        log_every=log_every, log_prefix=log_prefix, config=config,
    )  # fmt: skip
    return _TrainRun(loss_module, optimizer, data, kw).run(resume, final_record, progress, desc)


class ContinuingChains:
    """An env's tensor face whose chains continue across :func:`run_online` calls.

    ``run_online`` starts every call (that does not resume a checkpoint) with
    ``env.reset_tensors()``: right for an episodic driver that runs one episode per call, wrong
    for a continuing chain run in pieces (a run split into calls of k steps, a pre-learning
    period followed by the run proper, a benchmark timing repeated calls): each call would
    restart every chain from s₀, and the LSD critic's statistics, which assume the φ(s_t) of a
    transition is the φ(s_{t+1}) of the one before (:mod:`torchrl_nsg.modules.lsd_critic`),
    would see a jump. Wrapped, a reset of every chain (``mask=None``) after the first returns the
    current observation instead of drawing s₀ anew; a masked reset (an episode end) resets
    those chains as the env does. A run split into calls then equals the run in one call, bit
    for bit (tests/test_run_online_lslsd.py). The wrapper has the tensor face and the run state
    (checkpoints) only: compiled chunks (``compile=True``) need the env itself.

    Examples:
        >>> import torch
        >>> from torchrl_nsg.envs import FiniteMDPEnv, kakade_two_state
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> from torchrl_nsg.objectives import NTDLoss
        >>> mdp = kakade_two_state()
        >>> env = ContinuingChains(FiniteMDPEnv.from_mdp(mdp, batch_size=(2,), seed=0))
        >>> policy = SigmoidPolicy(2, population_shape=(2,), theta0=mdp.theta0)
        >>> loss = NTDLoss(policy, gamma=0.9)
        >>> g = torch.Generator().manual_seed(0)
        >>> _ = run_online(env, loss, steps=50, lr=0.1, generator=g)
        >>> _ = run_online(env, loss, steps=50, lr=0.1, generator=g)  # steps 50..99 of one chain
    """

    def __init__(self, env) -> None:
        self.env, self.obs = env, None

    def reset_tensors(self, mask: torch.Tensor | None = None) -> torch.Tensor:
        if mask is None and self.obs is not None:
            return self.obs
        self.obs = self.env.reset_tensors(mask)
        return self.obs

    def step_tensors(self, action: torch.Tensor):
        out = self.env.step_tensors(action)
        self.obs = out[0]
        return out

    def get_run_state(self) -> dict:
        return {"env": self.env.get_run_state(), "observation": self.obs}

    def set_run_state(self, state: dict) -> None:
        self.env.set_run_state(state["env"])
        self.obs = state["observation"]


class StopRun(Exception):
    """Raised by a :func:`run_online` ``on_step`` hook to end the run after the current step
    (e.g. fig 3.4: every learner has met the success criterion, or a wall-time limit); the run
    then records and checkpoints as if ``steps`` were that step count, and its result's
    ``"steps_run"`` says how many ran."""


def _per_learner_rate(lr: float | torch.Tensor, theta: torch.Tensor, npop: int) -> torch.Tensor:
    """α ``[*pop, 1...]`` broadcasting against θ ``[*pop, d]``; refused unless finite, ≥ 0."""
    pop = theta.shape[:npop]
    try:
        a = torch.as_tensor(lr, dtype=theta.dtype, device=theta.device)
        a = a.expand(pop) if a.ndim == 0 else a.reshape(pop)
    except (RuntimeError, TypeError, ValueError):
        raise ValueError(
            f"lr: expected a number or one value per learner {tuple(pop)}, got {lr!r}"
        ) from None
    if not bool(torch.isfinite(a).all()) or bool((a < 0).any()):
        raise ValueError(f"lr: must be finite and >= 0, got {lr!r}")
    return a.reshape(*pop, *([1] * (theta.ndim - npop))).clone()


def _learn_step(
    env,
    policy: ScorePolicy,
    loss: StreamingLoss,
    hook: Callable[[Transition], torch.Tensor | None] | None,
    theta: torch.Tensor | None,
    alpha: torch.Tensor,
    obs: torch.Tensor,
    generator: torch.Generator | None = None,
    u_pol: torch.Tensor | None = None,
    u_env: torch.Tensor | None = None,
) -> Transition:
    """One step of :func:`run_online`, the same in its eager loop and in every step of a
    compiled chunk (:mod:`torchrl_nsg._compiled`): a ~ π(·|s) and ψ = ∇θ ln π(a|s)
    ``[*chains, d]`` in one pass (``policy.sample_with_score``, drawing from ``generator``, or
    fed the chunk's draws ``u_pol [*chains]``), the env's transition (``env.step_tensors``, fed
    ``u_env [*chains]`` when given), the estimator's recursion (``loss.step``,
    ``loss.end_slice``), the direction d = ``loss.actor_direction(ψ)`` ``[*pop, d]`` and
    θ := θ + α·d in place, then ``hook(transition)``, whose bool ``[*pop]`` mask (or ``None``)
    stops learners for good. A learner whose d is not finite takes no step and keeps α = 0.

    ``theta [*pop, d]`` is the flat θ of a :class:`~torchrl_nsg.modules.ScorePolicy`
    (``None``: ``policy.apply_direction_`` moves the actor's own parameters); ``alpha
    [*pop, 1...]`` is updated in place. No host read: the step traces into one graph. Returns
    the step's :class:`~torchrl_nsg.objectives.common.Transition`.
    """
    if u_pol is None:
        a, psi = policy.sample_with_score(obs, generator)
    else:
        a, psi = policy.sample_with_score(obs, None, u_pol)
    nobs, r, done, term = env.step_tensors(a) if u_env is None else env.step_tensors(a, u_env)
    tr = Transition(obs, a, r, nobs, psi, done, term)
    loss.step(tr)
    loss.end_slice()
    w = loss.actor_direction(psi)  # direction(), Fisher-length bounded when configured
    ok = torch.isfinite(w).all(-1, keepdim=True)
    alpha.mul_(ok)  # a learner whose direction was not finite stops for good
    w = torch.where(ok, w, 0.0)
    if theta is not None:
        theta.addcmul_(alpha, w)
    else:  # e.g. an ActorScorePolicy: the direction goes to the actor's own parameters
        policy.apply_direction_(w, alpha.reshape(policy.population_shape))
    if hook is not None and (stop := hook(tr)) is not None:
        alpha.mul_(~stop.reshape(alpha.shape))
    return tr


def _check_run_args(env, loss, steps, record_every, max_abs_theta, checkpoint_every, log_every,
                    chunk, compile, on_step, step_hook, on_chunk=None) -> tuple:  # fmt: skip
    """:func:`run_online`'s checks of its plain arguments, env and loss, in the order a bad
    call meets them; returns ``steps, record_every, record_at, max_abs_theta,
    checkpoint_every, log_every, chunk`` as checked."""
    steps = check_int("steps", steps, 0, strict=False)
    if isinstance(record_every, Sequence):
        record_at = {check_int(f"record_every[{i}]", k, 0) for i, k in enumerate(record_every)}
        record_every = 0
    else:
        record_every = check_int("record_every", record_every, 1, strict=False)
        record_at = None
    if max_abs_theta is not None:
        max_abs_theta = check_in_range(
            "max_abs_theta", max_abs_theta, 0.0, math.inf, low_inclusive=False
        )
    checkpoint_every = check_int("checkpoint_every", checkpoint_every, 0, strict=False)
    log_every = check_int("log_every", log_every, 0, strict=False)
    chunk = check_int("chunk", chunk, 1, strict=False)
    if compile:
        from torchrl_nsg._compiled import check_compilable

        check_compilable(env)
        if on_step is not None:
            raise ValueError(
                "on_step: a per-step hook cannot run inside compiled chunks (a step_hook of "
                "tensor ops can)"
            )
    if step_hook is not None and not callable(step_hook):
        raise ValueError(f"step_hook: expected a callable or None, got {type(step_hook).__name__}")
    if on_chunk is not None and (not compile or not callable(on_chunk)):
        raise ValueError(
            "on_chunk: a callable, called between compiled chunks (compile=True; the eager "
            f"loop's per-step hook is on_step), got {type(on_chunk).__name__} with "
            f"compile={compile!r}"
        )
    if not isinstance(loss, StreamingLoss):
        raise ValueError(f"loss: expected a StreamingLoss, got {type(loss).__name__}")
    for name in ("reset_tensors", "step_tensors"):
        if not callable(getattr(env, name, None)):
            raise ValueError(f"env: {type(env).__name__} has no tensor face ({name})")
    flat = type(loss.actor_network).apply_direction_ is ScorePolicy.apply_direction_
    if compile and not flat:
        raise ValueError("loss: compiled chunks need a policy with a flat θ (a ScorePolicy)")
    return steps, record_every, record_at, max_abs_theta, checkpoint_every, log_every, chunk


class _OnlineRun:
    """One call of :func:`run_online` after its checks: the state a checkpoint holds (α
    ``[*pop, 1...]``, ``diverged [*pop]``, the observation, a reset due, the records), the
    resume, the record points and the two loops (eager, compiled chunks)."""

    def __init__(self, env, loss: StreamingLoss, kw: dict[str, Any]) -> None:
        (self.steps, self.record_every, self.record_at, self.max_abs_theta,
         self.checkpoint_every, log_every, self.chunk) = _check_run_args(
            env, loss, kw["steps"], kw["record_every"], kw["max_abs_theta"],
            kw["checkpoint_every"], kw["log_every"], kw["chunk"], kw["compile"], kw["on_step"],
            kw["step_hook"], kw["on_chunk"],
        )  # fmt: skip
        self.env, self.loss, self.policy = env, loss, loss.actor_network
        self.generator, self.on_step = kw["generator"], kw["on_step"]
        self.step_hook, self.on_chunk = kw["step_hook"], kw["on_chunk"]
        pop = self.policy.population_shape
        flat = type(self.policy).apply_direction_ is ScorePolicy.apply_direction_
        theta = self.policy.theta
        self.theta = theta if flat else None  # flat θ: the parameter itself, updated in place
        self.alpha = _per_learner_rate(kw["lr"], theta, len(pop))
        self.alpha0 = self.alpha.reshape(pop).clone()
        self.path = check_checkpoint_path(kw["checkpoint_path"])  # last: creates a directory
        if self.path is not None and not callable(getattr(env, "get_run_state", None)):
            raise ValueError(f"env: {type(env).__name__} cannot save its state (get_run_state)")
        self.record = dict(kw["record"] or {})
        # without record fns and θ bound, keep() only notes the step
        self.light = not self.record and self.max_abs_theta is None
        self.records = _Records(self.record, kw["logger"], log_every, kw["log_prefix"])
        self.diverged = torch.zeros(pop, dtype=torch.bool, device=theta.device)
        self.chash = None if kw["config"] is None else config_hash(kw["config"])
        self.start, self.obs, self.pending_reset = 0, None, None

    def resume(self) -> None:
        """Load the checkpoint at ``path``: env, loss, observation, records, α, ``diverged``,
        the generator; refused (ValueError, env put back) where it does not fit this run."""
        env, loss = self.env, self.loss
        state = load_checkpoint(self.path, _RUN_ENTRIES)
        check_checkpoint(state, self.chash, self.steps)
        if not callable(getattr(env, "set_run_state", None)):
            raise ValueError(f"env: {type(env).__name__} cannot restore its state (set_run_state)")
        saved_pop = state["diverged"].shape if torch.is_tensor(state["diverged"]) else None
        _check_population(saved_pop, self.policy.population_shape)
        env_before = env.get_run_state()  # put back if the loss's state does not fit
        try:
            env.set_run_state(state["env"])
        except (RuntimeError, ValueError, KeyError, TypeError) as e:
            raise ValueError(
                f"checkpoint_path: the checkpoint's env state does not fit this run's "
                f"{type(env).__name__} ({e}); use another checkpoint path or resume=False"
            ) from None
        try:
            load_module_state(loss, state["loss"], "loss")
        except ValueError:
            env.set_run_state(env_before)
            raise
        self.obs, self.pending_reset = state["observation"], state.get("pending_reset")
        self.records.load(state)
        self.diverged = diverged = state["diverged"]
        alpha = self.alpha
        alpha.mul_((~diverged).to(alpha.dtype).reshape(alpha.shape))
        alpha.mul_(state["alpha_live"].to(alpha.dtype))
        self.start = int(state["step"])
        if self.generator is None:
            torch.set_rng_state(state["rng"])
        else:
            self.generator.set_state(state["rng"])

    def save(self, step: int) -> None:
        """Checkpoint the run after ``step`` steps (nothing without ``checkpoint_path``)."""
        if self.path is None:
            return
        gen = self.generator
        atomic_save(
            {
                "step": step,
                "loss": self.loss.state_dict(),
                "env": self.env.get_run_state(),
                "observation": self.obs,
                "pending_reset": self.pending_reset,
                **self.records.state(),
                "diverged": self.diverged,
                "alpha_live": (self.alpha != 0).reshape(self.alpha.shape),
                "rng": torch.get_rng_state() if gen is None else gen.get_state(),
                "config_hash": self.chash,
            },
            self.path,
        )

    def recorded(self, t: int) -> bool:
        """Whether step ``t`` is a record point."""
        return (t in self.record_at) if self.record_at is not None else (t % self.record_every == 0)

    def keep(self, step: int) -> None:
        """Record at ``step``; with ``max_abs_theta``, stop the learners past it first."""
        if self.max_abs_theta is not None:
            npop = len(self.policy.population_shape)
            blown = (self.policy.theta.abs() > self.max_abs_theta).flatten(npop).any(-1)
            if bool(blown.any()):
                self.diverged.logical_or_(blown)
                alpha = self.alpha
                alpha.mul_((~self.diverged).to(alpha.dtype).reshape(alpha.shape))
        self.records.add(step, ((k, fn()) for k, fn in self.record.items()))

    def eager(self, bar: tqdm | None) -> None:
        """Steps ``start … steps − 1`` one :func:`_learn_step` at a time, with ``on_step``,
        episode resets, records and checkpoints between them."""
        env, loss, policy, theta, alpha = self.env, self.loss, self.policy, self.theta, self.alpha
        generator, hook, on_step, steps = self.generator, self.step_hook, self.on_step, self.steps
        record_at, record_every, every = self.record_at, self.record_every, self.checkpoint_every
        keep = self.records.steps.append if self.light else self.keep
        obs = self.obs
        for t in range(self.start, steps):
            if (t in record_at) if record_at is not None else (t % record_every == 0):
                keep(t)
            tr = _learn_step(env, policy, loss, hook, theta, alpha, obs, generator)
            if on_step is not None:
                try:
                    stop = on_step(t, tr)
                except StopRun:
                    stop, steps = None, t + 1  # ends the loop after this step's bookkeeping
                if stop is not None:
                    alpha.mul_(~stop.reshape(alpha.shape))
            obs, done = tr.next_observation, tr.done
            if done is not None and bool(done.any()):
                if t + 1 < steps:
                    obs = env.reset_tensors(done)
                else:  # the next call (or a resumed run) starts with this reset
                    self.pending_reset = done
            self.obs = obs
            if bar is not None:
                bar.update(1)
            if every and (t + 1) % every == 0:
                self.save(t + 1)
            if t + 1 == steps:
                break
        self.steps = steps

    def compiled(self, bar: tqdm | None) -> None:
        """Steps ``start … steps − 1`` in compiled chunks (:mod:`torchrl_nsg._compiled`; each
        step a :func:`_learn_step`), the records and checkpoints between chunks."""
        from torchrl_nsg._compiled import compiled_chunks  # torch._dynamo only when asked

        start, steps, every, recorded = self.start, self.steps, self.checkpoint_every, self.recorded

        def saved(t: int) -> bool:
            return bool(every) and t % every == 0

        light = self.light  # a record step that is only noted ends no chunk
        chunks = compiled_chunks(
            self.env, self.loss, self.alpha, self.obs, start, steps, self.generator, self.chunk,
            lambda t: saved(t) or (recorded(t) and not light), bar, self.step_hook,
            self.on_chunk,
        )  # fmt: skip
        noted = start
        for t, now, done in chunks:
            self.obs = now  # the observation a checkpoint saves
            if t == steps and done is not None and bool(done.any()):
                self.pending_reset = done  # the next call (or a resumed run) starts with it
            if light:
                self.records.steps.extend(s for s in range(noted, t) if recorded(s))
                noted = t
            if t > start and saved(t):
                self.save(t)
            if not light and t < steps and recorded(t):
                self.keep(t)

    def run(self, compiled: bool, final_record: bool, bar: tqdm | None) -> dict[str, Any]:
        """The steps (after a reset due), the last checkpoint and record; the result."""
        with torch.no_grad():
            if self.start < self.steps:
                if self.pending_reset is not None:
                    self.obs = self.env.reset_tensors(self.pending_reset)
                    self.pending_reset = None
                obs, nfeat = self.obs, len(self.policy.feature_shape)
                self.loss.prepare(obs.shape[: obs.ndim - nfeat])  # the chains [*pop, *rest]
                (self.compiled if compiled else self.eager)(bar)
            self.save(self.steps)
            if final_record and (not self.records.steps or self.records.steps[-1] != self.steps):
                self.keep(self.steps)
        diverged, alpha = self.diverged, self.alpha
        diverged |= (alpha == 0).reshape(diverged.shape) & (self.alpha0 != 0)
        diverged |= ~torch.isfinite(self.loss.direction()).all(-1)
        return {**self.records.result(), "diverged": diverged, "steps_run": self.steps}


def run_online(
    env,
    loss: StreamingLoss,
    *,
    steps: int,
    lr: float | torch.Tensor,
    generator: torch.Generator | None = None,
    record: Mapping[str, Callable[[], torch.Tensor]] | None = None,
    record_every: int | Sequence[int] = 1,
    final_record: bool = True,
    max_abs_theta: float | None = None,
    checkpoint_path: str | os.PathLike | None = None,
    checkpoint_every: int = 0,
    config: Any = None,
    resume: bool = True,
    logger=None,
    log_every: int = 0,
    log_prefix: str = "",
    progress: bool | tqdm = False,
    desc: str | None = None,
    on_step: Callable[[int, Transition], torch.Tensor | None] | None = None,
    step_hook: Callable[[Transition], torch.Tensor | None] | None = None,
    on_chunk: Callable[[int, int], None] | None = None,
    compile: bool = False,
    chunk: int = 16,
    num_threads: int | None = 1,
) -> dict[str, torch.Tensor]:
    """Per-step online learning: ``steps`` transitions, θ := θ + α·direction after each.

    Args:
        env: an env with the tensor face ``reset_tensors(mask=None) -> observation``,
            ``step_tensors(action) -> (next_observation, reward, done, terminated)`` and, for
            checkpoints, ``get_run_state()``/``set_run_state(state)`` (e.g.
            :class:`~torchrl_nsg.envs.FiniteMDPEnv`, :class:`~torchrl_nsg.envs.PendulumSwingUpEnv`);
            its batch is ``[*pop, *rest]``.
        loss: a :class:`~torchrl_nsg.objectives.common.StreamingLoss` whose ``actor_network``
            is a :class:`~torchrl_nsg.modules.ScorePolicy` with ``sample_with_score``.
        steps: number of transitions (and updates).
        lr: α ≥ 0, one number or one per learner ``[*pop]`` (θ := θ + α·direction).
        generator: the policy's sampling generator (``None``: torch's global RNG, the draws of
            the TorchRL face; its state is checkpointed either way).
        record: ``{name: fn}``; ``fn()`` (a tensor, e.g. the exact R(θ) of every learner) is
            stored at steps ``0, k, 2k, …`` (``k = record_every``; or at the steps of a sequence
            ``record_every``, e.g. a geometric grid) before that step's update, and after the
            last update when ``final_record``.
        max_abs_theta: optional bound B: at every recorded step, a learner with some
            ``|θ_i| > B`` is flagged ``diverged`` and takes no further step (e.g. a learning
            rate that sends θ to 1e6 without ever producing a NaN).
        checkpoint_path, checkpoint_every, config, resume: as :func:`train_online`.
        logger, log_every, log_prefix: the population mean of every recorded value is logged.
        progress, desc: a tqdm bar.
        on_step: optional ``fn(t, transition)`` called after step t's update (per-step
            bookkeeping of an experiment, e.g. Algorithm 3's hidden-unit criterion); it may
            return a bool ``[*pop]`` mask of learners to stop for good, or raise
            :class:`StopRun` to end the whole run after step t. Eager only.
        step_hook: optional ``fn(transition)`` called after each step's update (before
            ``on_step``), eager and traced into compiled chunks alike: tensor ops only (no host
            reads, no branching on tensor values; e.g. the pendulum figures' reward sums); it
            may return a bool ``[*pop]`` mask of learners to stop for good. An ``nn.Module``
            hook keys the compiled graphs by its plain settings, as the loss does.
        on_chunk: optional ``fn(t, n)`` called eagerly after each graph call of the compiled
            path (``compile=True`` only): ``n`` steps (a chunk of K, or one step of a shorter
            stretch) ending at step ``t``, e.g. Algorithm 3's decision at a block end from the
            sums a ``step_hook`` accumulated in the graph
            (:func:`~torchrl_nsg.episodic.run_episodes`). It may change the modules' state in
            place (θ, a policy's active units): the next chunk reads it (no recompilation).
            Chunks end where they would without it.
        compile, chunk: ``compile=True`` runs ``chunk`` = K consecutive steps as one
            ``torch.compile``d graph (:mod:`torchrl_nsg._compiled`: the chunk's random numbers
            drawn up front, so other bits than the eager default, the same to rounding given the
            same draws; an env with ``step_uniforms``, no ``on_step``; the first call of a
            setting compiles; a loss that does not trace into one graph runs eagerly with a
            warning). A chunk ends at every record and checkpoint step.
        num_threads: torch's intra-op threads during the run, restored after (default 1: a
            step is a few dozen small ops, where more threads only add synchronization);
            ``None`` leaves the setting alone.

    Episodes: where ``step_tensors`` reports ``done``, those chains are reset
    (``reset_tensors(done)``) before the next step; a reset due after the last step of a call
    is done at the start of the next call (or of the resumed run).

    Returns:
        ``{"step": [K], name: [K, ...], "diverged": [*pop], "steps_run": int}`` — ``diverged``
        marks the learners whose direction was ever not finite (they stopped at their last
        finite θ); ``steps_run`` is ``steps`` unless ``on_step`` raised :class:`StopRun`.

    Refused before any work, with a ValueError naming the argument: the integer arguments
    (``steps``, ``record_every``, ``checkpoint_every``, ``log_every``, ``chunk``,
    ``num_threads``) when not integers or out of range, ``lr`` and ``max_abs_theta`` out of
    range, a ``checkpoint_path`` that is not a writable file path, an env without
    ``get_run_state`` when checkpoints are asked for, an ``on_chunk`` without ``compile`` (or
    an ``on_step`` with it); when resuming, a checkpoint that cannot
    be read, of another config, of a longer run, of another population shape, or whose loss
    or env state does not fit (``checkpoint_path``). A NaN observation, reward or score of
    one learner met during the run is not refused: that learner is flagged ``diverged`` and
    stops, the others go on unchanged (no host read per step is spent on checks).

    Examples:
        >>> from torchrl_nsg.envs import FiniteMDPEnv, kakade_two_state
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> from torchrl_nsg.objectives import NTDLoss
        >>> mdp = kakade_two_state()
        >>> env = FiniteMDPEnv.from_mdp(mdp, batch_size=(4,), seed=0)
        >>> policy = SigmoidPolicy(2, population_shape=(4,), theta0=mdp.theta0)
        >>> loss = NTDLoss(policy, gamma=0.9, beta=0.99, alpha_w=0.05)
        >>> out = run_online(env, loss, steps=200, lr=0.05, record={"theta": lambda: policy.theta})
        >>> out["theta"].shape, out["step"][-1].item()
        (torch.Size([201, 4, 2]), 200)
    """
    kw = dict(
        steps=steps, lr=lr, generator=generator, record=record, record_every=record_every,
        max_abs_theta=max_abs_theta, checkpoint_path=checkpoint_path,
        checkpoint_every=checkpoint_every, config=config, logger=logger, log_every=log_every,
        log_prefix=log_prefix, on_step=on_step, step_hook=step_hook, on_chunk=on_chunk,
        compile=compile, chunk=chunk,
    )  # fmt: skip
    with threads(num_threads):
        run = _OnlineRun(env, loss, kw)
        if run.path is not None and run.path.exists() and resume:
            run.resume()
        if run.obs is None:
            run.obs = env.reset_tensors()
        bar = _progress_bar(progress, run.steps, run.start, desc)
        try:
            return run.run(compile, final_record, bar)
        finally:
            if bar is not None and not isinstance(progress, tqdm):
                bar.close()
