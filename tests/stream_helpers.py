"""Shared pieces of the streaming-loss tests: the standard small slice and a Collector drive."""

from __future__ import annotations

import itertools
from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from test_value_critic import population_rollout
from torchrl.collectors import Collector


def small_slice(steps: int = 30):
    """3 learners × 5 chains × ``steps`` of the value-critic tests' populations (seed 5)."""
    return population_rollout(5, 3, steps)


def drive_by_collector(
    env, policy, make_loss: Callable[[], torch.nn.Module], *, chains: int, steps: int, batches: int
) -> tuple[torch.nn.Module, TensorDictBase, torch.nn.Module, TensorDictBase]:
    """Feed ``batches`` Collector slices ``[chains, steps]`` to ``make_loss()`` one by one.

    Asserts the slice shapes and that consecutive slices continue each chain; also feeds the
    concatenated slices to a second ``make_loss()``. Returns ``(loss, output of the last slice,
    whole, output of whole)`` so that each test compares the two in its own terms.
    """
    collector = Collector(
        env,
        policy,
        frames_per_batch=chains * steps,
        total_frames=chains * steps * batches,
        auto_register_policy_transforms=False,
    )
    loss = make_loss()
    collected = []
    try:
        for td in collector:
            assert td.batch_size == (chains, steps)
            collected.append(td.clone())
            out = loss(td)
    finally:
        collector.shutdown()
    assert len(collected) == batches
    for a, b in itertools.pairwise(collected):  # consecutive batches continue each chain
        assert torch.equal(a["next", "state"][:, -1], b["state"][:, 0])
    whole = make_loss()
    return loss, out, whole, whole(torch.cat(collected, -1))
