"""Deprecated alias of :mod:`torchrl_nsg.experiments.swing_up` (renamed so that it no longer
looks like the env module :mod:`torchrl_nsg.envs.pendulum`); removed in the next release."""

import warnings

from torchrl_nsg.experiments.swing_up import *  # noqa: F403
from torchrl_nsg.experiments.swing_up import __all__  # noqa: F401

warnings.warn(
    "torchrl_nsg.experiments.pendulum is renamed torchrl_nsg.experiments.swing_up; the old name "
    "is removed in the next release",
    DeprecationWarning,
    stacklevel=2,
)
