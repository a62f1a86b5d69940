"""One registry of the package's algorithms: a name → its loss class and its config schema.

Every experiment builds its losses here by name (:func:`build_loss`), with the loss's own keyword
arguments; :func:`loss_schema` gives the dataclass of the scalar hyper-parameters that a config
(Hydra, a CLI) can set for a name, with the constructor's defaults, so that an unknown key or a
value of the wrong type is refused before any work. The networks (actor, critics, feature maps)
and tensors (exact references, bases) are arguments, not config.

========================  ==================================================  =============
name                      loss                                                thesis
========================  ==================================================  =============
``ntd``                   :class:`~torchrl_nsg.objectives.NTDLoss`            ch. 3.2
``extended_ntd``          :class:`~torchrl_nsg.objectives.ExtendedNTDLoss`    ch. 3.3
``nac``                   :class:`~torchrl_nsg.objectives.NACLoss`            ch. 3.2.5
``kimura_ac``             :class:`~torchrl_nsg.objectives.KimuraACLoss`       ch. 3.4.3
``gpomdp``                :class:`~torchrl_nsg.objectives.GPOMDPLoss`         ch. 4.4
``konda_ac``              :class:`~torchrl_nsg.objectives.KondaActorCriticLoss` ch. 4.4
``lslsd_pg``              :class:`~torchrl_nsg.objectives.LSLSDPGLoss`        ch. 4.3
``nsg``                   :class:`~torchrl_nsg.objectives.NSGLoss`            ch. 5.3
``exact_metric``          :class:`~torchrl_nsg.objectives.ExactMetricLoss`    ch. 5.5
========================  ==================================================  =============
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
from typing import Any

import torch

from torchrl_nsg.objectives.exact_metric import ExactMetricLoss
from torchrl_nsg.objectives.extended_ntd import ExtendedNTDLoss
from torchrl_nsg.objectives.gpomdp import GPOMDPLoss
from torchrl_nsg.objectives.kimura_ac import KimuraACLoss
from torchrl_nsg.objectives.konda_ac import KondaActorCriticLoss
from torchrl_nsg.objectives.lslsd_pg import LSLSDPGLoss
from torchrl_nsg.objectives.nac import NACLoss
from torchrl_nsg.objectives.nsg import NSGLoss
from torchrl_nsg.objectives.ntd import NTDLoss

__all__ = ["LOSSES", "build_loss", "loss_class", "loss_schema"]

#: algorithm name -> its loss class
LOSSES: dict[str, type[torch.nn.Module]] = {
    "ntd": NTDLoss,
    "extended_ntd": ExtendedNTDLoss,
    "nac": NACLoss,
    "kimura_ac": KimuraACLoss,
    "gpomdp": GPOMDPLoss,
    "konda_ac": KondaActorCriticLoss,
    "lslsd_pg": LSLSDPGLoss,
    "nsg": NSGLoss,
    "exact_metric": ExactMetricLoss,
}

_SCALARS = {"float": float, "int": int, "bool": bool, "str": str}


def loss_class(name: str) -> type[torch.nn.Module]:
    """The loss class registered as ``name`` (``ValueError`` naming the choices otherwise)."""
    if name not in LOSSES:
        raise ValueError(f"algorithm: must be one of {sorted(LOSSES)}, got {name!r}")
    return LOSSES[name]


def _keywords(cls: type) -> dict[str, inspect.Parameter]:
    """The parameters of ``cls.__init__`` that can be given by name, through ``**kwargs``
    handed to the parent class (extended NTD passes its NTD arguments on)."""
    params = inspect.signature(cls.__init__).parameters
    out: dict[str, inspect.Parameter] = {}
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):
        out.update(_keywords(cls.__mro__[1]))
    named = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    out.update({n: p for n, p in params.items() if p.kind in named and n != "self"})
    return out


def _scalar_type(annotation: str) -> Any:
    """``float``, ``int``, ``bool``, ``str`` (or ``X | None``) for an annotation made of one
    of them, ``None`` and ``torch.Tensor`` (a per-learner value; the config gives one number);
    ``None`` for anything else (networks, tensors, callables, deprecated names)."""
    parts = [p.strip() for p in str(annotation).split("|")]
    kinds = [p for p in parts if p in _SCALARS]
    if len(kinds) != 1 or any(p not in (*_SCALARS, "None", "torch.Tensor") for p in parts):
        return None
    kind = _SCALARS[kinds[0]]
    return kind | None if "None" in parts else kind


@functools.cache
def loss_schema(name: str) -> type:
    """The dataclass ``<Loss>Config`` of the scalar keyword arguments of algorithm ``name``,
    with the constructor's defaults (a field per ``float``/``int``/``bool``/``str`` argument,
    optional where the loss takes ``None``).

    Examples:
        >>> import dataclasses
        >>> schema = loss_schema("ntd")
        >>> schema.__name__, schema().gamma, schema().max_gain
        ('NTDLossConfig', 0.9, None)
        >>> "value_critic" in {f.name for f in dataclasses.fields(schema)}  # a network
        False
    """
    cls = loss_class(name)
    fields = []
    for pname, p in _keywords(cls).items():
        kind = _scalar_type(p.annotation)
        if kind is not None and p.default is not inspect.Parameter.empty:
            fields.append((pname, kind, dataclasses.field(default=p.default)))
    return dataclasses.make_dataclass(f"{cls.__name__}Config", fields)


def build_loss(name: str, *networks: Any, **kwargs: Any) -> torch.nn.Module:
    """The loss of algorithm ``name`` on ``networks`` (the actor, then the loss's optional
    positional arguments: a critic, or ``P, R, features`` for ``exact_metric``) with the
    loss's keyword arguments ``kwargs``; a keyword the loss does not take is refused
    (``ValueError`` naming it and the allowed ones).

    Examples:
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> loss = build_loss("ntd", SigmoidPolicy(2), gamma=0.95, lam_w=0.5)
        >>> type(loss).__name__, loss.lam_w
        ('NTDLoss', 0.5)
        >>> build_loss("ntd", SigmoidPolicy(2), gama=0.95)
        Traceback (most recent call last):
        ...
        ValueError: ntd.gama: not an argument of NTDLoss (allowed: ...)
    """
    cls = loss_class(name)
    allowed = _keywords(cls)
    for key in kwargs:
        if key not in allowed:
            raise ValueError(
                f"{name}.{key}: not an argument of {cls.__name__} (allowed: {sorted(allowed)})"
            )
    return cls(*networks, **kwargs)
