"""Counter-based random numbers for the simulator's per-step randomness.

Sensing noise, random link loss and random attack bursts need fresh random numbers at every
step, inside a step that may be ``torch.compile``-d. A stateful generator there would make
the compiled and the eager step draw different numbers, and a trainer that resets some
environments would shift every other environment's stream. Instead each number is a hash
of (environment key, step, element, stream): the same inputs give the same number, eagerly
or compiled, whatever else runs in the batch.

The hash is a 32-bit integer mixer (xorshift-multiply rounds, multipliers below 2^31 so
that every product fits in int64 without overflow), good enough for simulation noise, not
for cryptography.
"""

from __future__ import annotations

import math

import torch

_MASK = 0xFFFFFFFF
#: Stream ids: one per use, so that two uses never share numbers.
STREAMS = {"position_noise": 1, "velocity_noise": 2, "loss": 3, "loss_state": 4, "bursts": 5}


def _mix(x: torch.Tensor) -> torch.Tensor:
    """One 32-bit avalanche round on non-negative int64 values below 2^32."""
    x = x ^ (x >> 16)
    x = (x * 0x7FEB352D) & _MASK
    x = x ^ (x >> 15)
    x = (x * 0x68E31DA5) & _MASK
    return x ^ (x >> 16)


def uniform(key: torch.Tensor, step: torch.Tensor, shape: tuple[int, ...],
            stream: str) -> torch.Tensor:
    """Uniform numbers in the open interval (0, 1).

    Shapes:
        key ``[B]`` int64 (per environment, drawn at reset), step ``[B]`` int64; returns
        ``[B, *shape]`` float32. Element e of environment b at step t depends only on
        (key[b], t, e, stream).
    """
    n = math.prod(shape)
    idx = torch.arange(n, device=key.device, dtype=torch.int64)
    h = _mix((key & _MASK) ^ STREAMS[stream])
    h = _mix((h + (step & _MASK)) & _MASK)
    h = _mix((h[:, None] + idx) & _MASK)
    u = ((h >> 8).to(torch.float32) + 0.5) * (1.0 / (1 << 24))
    return u.reshape(key.shape[0], *shape)


def normal(key: torch.Tensor, step: torch.Tensor, shape: tuple[int, ...],
           stream: str) -> torch.Tensor:
    """Standard normal numbers ``[B, *shape]`` (Box-Muller on two uniform streams)."""
    u = uniform(key, step, (2, *shape), stream)
    return torch.sqrt(-2.0 * torch.log(u[:, 0])) * torch.cos((2.0 * math.pi) * u[:, 1])


def new_keys(batch: int, gen: torch.Generator) -> torch.Tensor:
    """``[B]`` int64 environment keys drawn from ``gen`` (at reset)."""
    return torch.randint(0, 1 << 31, (batch,), generator=gen, dtype=torch.int64)
