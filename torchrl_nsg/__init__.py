"""torchrl_nsg: natural (stationary) policy gradients for TorchRL (Morimura 2008)."""

__version__ = "0.1.0"
