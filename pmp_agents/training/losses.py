"""The regression loss of every NeuralPMP term (SPEC §3 "Loss reductions")."""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["regression_loss"]


def regression_loss(pred: torch.Tensor, target: torch.Tensor, kind: str = "mse") -> torch.Tensor:
    """Batch mean of the per-sample sum over components: ``"mse"`` or ``"smooth_l1"`` (β=1)."""
    if pred.ndim == 1:
        pred, target = pred[:, None], target[:, None]
    if kind == "mse":
        per = (pred - target).pow(2)
    else:
        per = F.smooth_l1_loss(pred, target, reduction="none", beta=1.0)
    return per.reshape(per.shape[0], -1).sum(-1).mean()
