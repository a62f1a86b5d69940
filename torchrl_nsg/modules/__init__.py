"""Layer 3: policies, feature maps and critics."""

from torchrl_nsg.modules.actor_adapter import ActorScorePolicy, as_score_policy
from torchrl_nsg.modules.finite_policies import FinitePolicy, SigmoidPolicy, SoftmaxPolicy
from torchrl_nsg.modules.gaussian_mlp import GaussianMLPPolicy
from torchrl_nsg.modules.hidden_unit_adjustment import HiddenUnitAdjuster
from torchrl_nsg.modules.lsd_critic import LSDCritic
from torchrl_nsg.modules.random_features import RandomFourierFeatures
from torchrl_nsg.modules.rbf import NormalizedRBF, state_from_observation
from torchrl_nsg.modules.score_policy import ScorePolicy
from torchrl_nsg.modules.value_critic import (
    LinearValueCritic,
    LSTDLambdaValueCritic,
    TDLambdaValueCritic,
)

__all__ = [
    "ActorScorePolicy",
    "FinitePolicy",
    "GaussianMLPPolicy",
    "HiddenUnitAdjuster",
    "LSDCritic",
    "LSTDLambdaValueCritic",
    "LinearValueCritic",
    "NormalizedRBF",
    "RandomFourierFeatures",
    "ScorePolicy",
    "SigmoidPolicy",
    "SoftmaxPolicy",
    "TDLambdaValueCritic",
    "as_score_policy",
    "state_from_observation",
]
