"""Layer 4: TorchRL loss modules, one algorithm per file."""

from torchrl_nsg.objectives.exact_metric import METRICS, STEP_RULES, ExactMetricLoss
from torchrl_nsg.objectives.ntd import NTDLoss

__all__ = ["METRICS", "STEP_RULES", "ExactMetricLoss", "NTDLoss"]
