"""The package's one test for "inside a traced graph" (docs/design.md, *Rules for a compilable
loss*).

Eager code may read the device from the host (``bool(mask.any())``) to skip work that would
change nothing, and may keep memo caches keyed on a tensor's identity and version. Neither is
allowed inside a graph that ``torch.compile`` traces (``run_online(compile=True)``'s chunks): a
host read breaks the graph ("could not guard on data-dependent expression") and a cache would
be baked into it. The three helpers below are the only places that ask:

* :func:`host_any` — the host's answer to "does any element of ``x`` hold?", or ``True`` while
  tracing. Callers use it only to *skip* a step whose masked form is a no-op when the answer is
  ``False`` (a reset of traces where no episode ended, a solve after zero steps), so that taking
  the step anyway is the same number.
* :func:`host_finite` — the host's answer to "is the 0-d sum ``x`` finite?", or ``False``
  while tracing. Callers use it to skip a containment step (masking the non-finite entries of a
  transition) that changes nothing when every entry is finite.
* :func:`tracing` — ``True`` while tracing: skip a memo cache, take the fused form of an
  operation (the same result, written without an extern call), or take the masked form of a
  step that eager code picks per learner from host-side summaries (the LSD critic's phases,
  ``torchrl_nsg/modules/lsd_critic.py``, *Compiled chunks*).

Example:
    >>> import torch
    >>> from torchrl_nsg._tracing import host_any, host_finite, tracing
    >>> host_any(torch.tensor([False, True])), host_any(torch.zeros(3)), tracing()
    (True, False, False)
    >>> host_finite(torch.tensor(1.0)), host_finite(torch.tensor(float("inf")))
    (True, False)
"""

from __future__ import annotations

import math

import torch

__all__ = ["host_any", "host_finite", "tracing"]


def tracing() -> bool:
    """``True`` inside a graph ``torch.compile`` traces (``torch.compiler.is_compiling()``)."""
    return torch.compiler.is_compiling()


def host_any(x: torch.Tensor) -> bool:
    """``bool(x.any())`` read on the host (nonzero counts as true), or ``True`` while tracing,
    where no host read may happen. Use it only where acting on ``True`` is correct for either
    answer (the masked form of the guarded step changes nothing when no element holds)."""
    if torch.compiler.is_compiling():
        return True
    return bool(x.any())


def host_finite(x: torch.Tensor) -> bool:
    """``math.isfinite(x.item())`` for a 0-d ``x`` read on the host, or ``False`` while
    tracing. Use it only where acting on ``False`` is correct for either answer (a sum is
    finite only if every term is: the guarded containment changes nothing when all are)."""
    if torch.compiler.is_compiling():
        return False
    return math.isfinite(x.item())
