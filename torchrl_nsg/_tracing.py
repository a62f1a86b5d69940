"""The package's one test for "inside a traced graph" (docs/design.md, *Rules for a compilable
loss*).

Eager code may read the device from the host (``bool(mask.any())``) to skip work that would
change nothing, and may keep memo caches keyed on a tensor's identity and version. Neither is
allowed inside a graph that ``torch.compile`` traces (``run_online(compile=True)``'s chunks): a
host read breaks the graph ("could not guard on data-dependent expression") and a cache would
be baked into it. The two helpers below are the only places that ask:

* :func:`host_any` — the host's answer to "does any element of ``x`` hold?", or ``True`` while
  tracing. Callers use it only to *skip* a step whose masked form is a no-op when the answer is
  ``False`` (a reset of traces where no episode ended, a solve after zero steps), so that taking
  the step anyway is the same number.
* :func:`tracing` — ``True`` while tracing: skip a memo cache, or take the fused form of an
  operation (the same result, written without an extern call).

Example:
    >>> import torch
    >>> from torchrl_nsg._tracing import host_any, tracing
    >>> host_any(torch.tensor([False, True])), host_any(torch.zeros(3)), tracing()
    (True, False, False)
"""

from __future__ import annotations

import torch

__all__ = ["host_any", "tracing"]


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
