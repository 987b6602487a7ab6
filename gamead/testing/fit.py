"""A tiny overfit for tests that a loss term must fall: a few AdamW steps on one fixed batch."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch


def loss_history(model: Any, batch: Any, cfg: Any, keys: Sequence[str], steps: int = 25,
                 lr: float = 5e-4) -> list[dict[str, float]]:  # fmt: skip
    """Train `model` (a GameAD of config `cfg`, in train mode) for `steps` AdamW steps on `batch` with the full loss
    (gamead.losses.compute_losses); returns, per step, the scalar loss terms named in `keys` that were present."""
    from gamead.losses import compute_losses

    opt = torch.optim.AdamW(model.parameters(), lr=lr)
    history = []
    for _ in range(steps):
        out, _ = model(batch)
        terms = compute_losses(out, batch, cfg)
        opt.zero_grad()
        terms.total.backward()
        opt.step()
        history.append({k: v for k, v in terms.scalars().items() if k in keys})
    return history
