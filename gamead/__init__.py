"""gamead: GameAD end-to-end autonomous driving (risk-prioritized game planning) in pure PyTorch."""

__version__ = "0.1.0"
