"""safe_torchrl: safe multi-agent RL on TorchRL with differentiable HOCBF safety layers."""

__version__ = "0.1.0"
