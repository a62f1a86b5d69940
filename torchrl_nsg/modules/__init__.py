"""Layer 3: policies, feature maps and critics."""

from torchrl_nsg.modules.finite_policies import FinitePolicy, SigmoidPolicy, SoftmaxPolicy
from torchrl_nsg.modules.lsd_critic import LSDCritic
from torchrl_nsg.modules.score_policy import ScorePolicy
from torchrl_nsg.modules.value_critic import (
    LinearValueCritic,
    LSTDLambdaValueCritic,
    TDLambdaValueCritic,
)

__all__ = [
    "FinitePolicy",
    "LSDCritic",
    "LSTDLambdaValueCritic",
    "LinearValueCritic",
    "ScorePolicy",
    "SigmoidPolicy",
    "SoftmaxPolicy",
    "TDLambdaValueCritic",
]
