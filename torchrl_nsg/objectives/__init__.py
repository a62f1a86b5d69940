"""Layer 4: TorchRL loss modules, one algorithm per file."""

from torchrl_nsg.objectives.exact_metric import METRICS, STEP_RULES, ExactMetricLoss
from torchrl_nsg.objectives.gpomdp import GPOMDPLoss
from torchrl_nsg.objectives.konda_ac import KondaActorCriticLoss
from torchrl_nsg.objectives.lslsd_pg import LSLSDPGLoss, estimate_epsilon
from torchrl_nsg.objectives.ntd import NTDLoss

__all__ = [
    "METRICS",
    "STEP_RULES",
    "ExactMetricLoss",
    "GPOMDPLoss",
    "KondaActorCriticLoss",
    "LSLSDPGLoss",
    "NTDLoss",
    "estimate_epsilon",
]
