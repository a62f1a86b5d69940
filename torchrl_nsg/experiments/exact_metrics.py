"""Deprecated alias of :mod:`torchrl_nsg.experiments.metric_comparison` (renamed so that it no
longer looks like :mod:`torchrl_nsg.objectives.exact_metric`); removed in the next release."""

import warnings

from torchrl_nsg.experiments._common import plateau_extent  # noqa: F401
from torchrl_nsg.experiments.metric_comparison import *  # noqa: F403
from torchrl_nsg.experiments.metric_comparison import __all__  # noqa: F401
from torchrl_nsg.training import PopulationSGD  # noqa: F401

warnings.warn(
    "torchrl_nsg.experiments.exact_metrics is renamed torchrl_nsg.experiments.metric_comparison "
    "(plateau_extent: experiments._common, PopulationSGD: torchrl_nsg.training); the old name "
    "is removed in the next release",
    DeprecationWarning,
    stacklevel=2,
)
