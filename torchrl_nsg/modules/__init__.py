"""Layer 3: policies, feature maps and critics."""

from torchrl_nsg.modules.finite_policies import FinitePolicy, SigmoidPolicy, SoftmaxPolicy

__all__ = ["FinitePolicy", "SigmoidPolicy", "SoftmaxPolicy"]
