"""Compiled chunks against the eager driver on the same noise (the pendulum's tests)."""

from __future__ import annotations

from collections.abc import Callable

import torch

from torchrl_nsg.modules import GaussianMLPPolicy


def chunked_then_replayed(monkeypatch, run_chunked: Callable, run_eager: Callable) -> tuple:
    """``(chunked, eager, n_drawn)``: ``run_chunked()`` with every chunk's standard normals
    recorded (``GaussianMLPPolicy.chunk_draws``), then ``run_eager()`` with the eager policy fed
    those normals in order (``sample_with_score``'s ``noise``), each after
    ``torch.manual_seed(0)``; ``sample_with_score`` is restored afterwards."""
    drawn: list[torch.Tensor] = []
    draws = GaussianMLPPolicy.chunk_draws

    def record(self, n, chains, generator=None):
        out = draws(self, n, chains, generator)
        drawn.extend(out.unbind(0))
        return out

    monkeypatch.setattr(GaussianMLPPolicy, "chunk_draws", record)
    torch.manual_seed(0)
    chunked = run_chunked()
    sample = GaussianMLPPolicy.sample_with_score
    fed = iter(drawn)
    monkeypatch.setattr(
        GaussianMLPPolicy,
        "sample_with_score",
        lambda self, obs, generator=None, noise=None: sample(self, obs, None, next(fed)),
    )
    torch.manual_seed(0)
    eager = run_eager()
    monkeypatch.setattr(GaussianMLPPolicy, "sample_with_score", sample)
    return chunked, eager, len(drawn)
