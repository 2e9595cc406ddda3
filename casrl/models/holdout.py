"""A holdout label per transition that stays the same for the whole run.

h is refitted on all data so far many times in a run (after every T_pre episode, and
for PETS after every adaptive episode), and its weights carry over from fit to fit.
A holdout drawn afresh at each fit is then mostly data the previous fit trained on, so
the score that early stopping reads is contaminated. Labelling each transition by a
hash of its own input row gives it one label for good, wherever it sits in the data
and whatever was evicted before it, with no state to checkpoint.
"""

from __future__ import annotations

import torch

_MIX = 0x45D9F3B  # an odd 28-bit constant of a well-known 32-bit integer mixer
_PRIME = 1_000_003
_MASK31 = 0x7FFFFFFF
_BINS = 1 << 20


def _mix(h: torch.Tensor) -> torch.Tensor:
    """Two rounds of xor-shift-multiply so neighbouring rows land in unrelated bins."""
    for _ in range(2):
        h = ((h ^ (h >> 16)) * _MIX) & _MASK31
    return h ^ (h >> 16)


def stable_holdout(inputs: torch.Tensor, ratio: float) -> torch.Tensor:
    """A boolean mask, True for held-out rows: about ``ratio`` of them, fixed per row content.

    The hash reads the float32 bit patterns, so it is exact integer arithmetic: the same
    row gets the same label on every host and in every fit.
    """
    if inputs.dim() != 2:
        raise ValueError(f"inputs must be (N, features), got shape {tuple(inputs.shape)}")
    bits = inputs.detach().to("cpu", torch.float32).contiguous().view(torch.int32).to(torch.int64) & 0xFFFFFFFF
    h = torch.zeros(bits.shape[0], dtype=torch.int64)
    for j in range(bits.shape[1]):
        h = ((h * _PRIME) ^ bits[:, j]) & _MASK31
    bins = _mix(h) % _BINS
    return (bins < int(round(ratio * _BINS))).to(inputs.device)
