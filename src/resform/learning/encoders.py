"""Neighbour encoders: the paper's additive GAT, an ML-Agents-style entity attention, and the
attention-free flatten baseline. All take the padded neighbour buffer and its mask.

Common shapes (``...`` any batch dims, M = N_max):
    self_obs ``[..., D_self]``, nbr ``[..., M, D_nbr]``, mask ``[..., M]`` bool
    -> ``[..., out_dim]``.

An empty neighbourhood (every row padding, as in the dual mode's normal mode) gives an
exact zero vector from the attention encoders, with finite gradients: the softmax is
taken over finite logits and then multiplied by the mask, so no ``-inf - -inf`` and no
``0 / 0`` can occur.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def masked_softmax(logits: torch.Tensor, mask: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Softmax over ``dim`` restricted to ``mask``; rows with no valid entry give all zeros.

    Never produces NaN: masked logits are replaced by a finite value before the max
    subtraction, and the normaliser is clamped away from zero.
    """
    logits = torch.where(mask, logits, torch.zeros_like(logits))
    logits = logits - logits.max(dim=dim, keepdim=True).values.detach()
    w = torch.exp(logits) * mask.to(logits.dtype)
    return w / w.sum(dim=dim, keepdim=True).clamp_min(1e-12)


class GATEncoder(nn.Module):
    r"""The paper's additive graph attention over the neighbour buffer (dense, masked).

    .. math::
        \alpha_{ji} = \mathrm{softmax}_{j \in \mathcal{N}_i}\,
            \mathrm{LeakyReLU}\big(\mathbf a^\top [\mathbf W_q s_i \,\|\, \mathbf W_k s_j]\big),
        \qquad s'_i = \sigma\Big(\sum_{j \in \mathcal N_i} \alpha_{ji} \mathbf W_v s_j\Big)

    with :math:`\sigma` the sigmoid, :math:`s_i` the follower's own observation (``o1``) and
    :math:`s_j` its neighbour rows (``o2``). With ``heads > 1`` each head has its own
    ``W_q, W_k, W_v, a`` and the outputs are concatenated. An empty neighbourhood gives
    :math:`s'_i = 0`, the same zero input the actor sees in the dual mode's normal mode.
    ``centered=True`` (our default) outputs :math:`\sigma(\cdot) - 1/2`: the paper's sigmoid
    moved to be zero-centred, so the actor's input does not jump by +1/2 on all channels
    whenever a neighbour appears (with the plain sigmoid, ``centered=False``, PPO learned the
    normal mode about twice as slowly; docs/design.md).

    Shapes:
        self_obs ``[..., D_self]``, nbr ``[..., M, D_nbr]``, mask ``[..., M]`` bool
        -> ``[..., heads * dim]``; :meth:`attention` returns ``[..., heads, M]``.
    """

    def __init__(self, self_dim: int, nbr_dim: int, dim: int = 64, heads: int = 1,
                 negative_slope: float = 0.01, centered: bool = True) -> None:
        super().__init__()
        self.dim, self.heads = dim, heads
        self.centered = centered
        self.w_q = nn.Linear(self_dim, heads * dim, bias=False)
        self.w_k = nn.Linear(nbr_dim, heads * dim, bias=False)
        self.w_v = nn.Linear(nbr_dim, heads * dim, bias=False)
        # a = [a_q ; a_k] per head, split so a^T [q || k] = a_q . q + a_k . k
        self.a_q = nn.Parameter(torch.empty(heads, dim))
        self.a_k = nn.Parameter(torch.empty(heads, dim))
        bound = 1.0 / math.sqrt(2 * dim)
        nn.init.uniform_(self.a_q, -bound, bound)
        nn.init.uniform_(self.a_k, -bound, bound)
        self.negative_slope = negative_slope

    @property
    def out_dim(self) -> int:
        return self.heads * self.dim

    def attention(self, self_obs: torch.Tensor, nbr: torch.Tensor,
                  mask: torch.Tensor) -> torch.Tensor:
        """Attention weights alpha ``[..., heads, M]`` (zeros on padding and empty rows)."""
        lead = self_obs.shape[:-1]
        M = nbr.shape[-2]
        q = self.w_q(self_obs).reshape(*lead, self.heads, self.dim)
        k = self.w_k(nbr).reshape(*lead, M, self.heads, self.dim)
        e = (q * self.a_q).sum(-1).unsqueeze(-1) + (k * self.a_k).sum(-1).transpose(-1, -2)
        e = nn.functional.leaky_relu(e, self.negative_slope)  # [..., heads, M]
        return masked_softmax(e, mask.unsqueeze(-2), dim=-1)

    def forward(self, self_obs: torch.Tensor, nbr: torch.Tensor,
                mask: torch.Tensor) -> torch.Tensor:
        return self.forward_with_aggregate(self_obs, nbr, mask)[0]

    def forward_with_aggregate(self, self_obs: torch.Tensor, nbr: torch.Tensor,
                               mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(s', agg)``: the output and the attention-weighted sum
        ``sum_j alpha_ji W_v s_j`` before the activation, both
        ``[..., heads * dim]`` and zero for an empty neighbourhood. The aggregate is linear
        in the neighbour rows, so a linear readout of it can be an exact weighted mean of
        per-neighbour estimates (the ``estimate`` fusion's link readout reads it)."""
        lead = self_obs.shape[:-1]
        M = nbr.shape[-2]
        alpha = self.attention(self_obs, nbr, mask)  # [..., H, M]
        v = self.w_v(nbr).reshape(*lead, M, self.heads, self.dim).transpose(-2, -3)  # [...,H,M,d]
        agg = (alpha.unsqueeze(-1) * v).sum(-2)  # [..., H, d]
        any_nbr = mask.any(dim=-1, keepdim=True).to(agg.dtype)  # [..., 1]
        agg = agg.reshape(*lead, self.heads * self.dim) * any_nbr
        out = torch.sigmoid(agg)
        if self.centered:  # sigma(x) - 1/2: a zero aggregate and an empty row both give 0
            out = out - 0.5
        return out * any_nbr, agg


class EntityAttentionEncoder(nn.Module):
    """ML-Agents-style entity attention (the ablation encoder).

    Each neighbour row is embedded together with the follower's own observation
    (entity embedding), passed through one residual multi-head self-attention block with
    LayerNorm (masked: padding neither attends nor is attended), and pooled by a masked
    mean. Empty neighbourhoods give zeros.

    Shapes:
        self_obs ``[..., D_self]``, nbr ``[..., M, D_nbr]``, mask ``[..., M]`` bool
        -> ``[..., dim]``.
    """

    def __init__(self, self_dim: int, nbr_dim: int, dim: int = 128, heads: int = 4) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError("dim must be divisible by heads")
        self.dim, self.heads = dim, heads
        self.embed = nn.Sequential(nn.Linear(self_dim + nbr_dim, dim), nn.ReLU(),
                                   nn.Linear(dim, dim))
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm = nn.LayerNorm(dim)

    @property
    def out_dim(self) -> int:
        return self.dim

    def forward(self, self_obs: torch.Tensor, nbr: torch.Tensor,
                mask: torch.Tensor) -> torch.Tensor:
        lead = nbr.shape[:-2]
        M = nbr.shape[-2]
        x = torch.cat([self_obs.unsqueeze(-2).expand(*lead, M, -1), nbr], dim=-1)
        h = self.embed(x)  # [..., M, dim]
        q, k, v = self.qkv(h).chunk(3, dim=-1)
        dh = self.dim // self.heads

        def split(t: torch.Tensor) -> torch.Tensor:
            return t.reshape(*lead, M, self.heads, dh).transpose(-2, -3)  # [..., H, M, dh]

        q, k, v = split(q), split(k), split(v)
        logits = q @ k.transpose(-1, -2) / math.sqrt(dh)  # [..., H, M, M]
        att = masked_softmax(logits, mask.unsqueeze(-2).unsqueeze(-2), dim=-1)
        y = (att @ v).transpose(-2, -3).reshape(*lead, M, self.dim)
        h = self.norm(h + self.proj(y))
        m = mask.unsqueeze(-1).to(h.dtype)
        return (h * m).sum(-2) / m.sum(-2).clamp_min(1.0)


class FlattenEncoder(nn.Module):
    """Attention-free baseline: the padded buffer flattened (rows and mask), no pooling.

    Shapes: nbr ``[..., M, D_nbr]``, mask ``[..., M]`` -> ``[..., M * (D_nbr + 1)]``.
    """

    def __init__(self, nbr_dim: int, n_max: int) -> None:
        super().__init__()
        self._out = n_max * (nbr_dim + 1)

    @property
    def out_dim(self) -> int:
        return self._out

    def forward(self, self_obs: torch.Tensor, nbr: torch.Tensor,
                mask: torch.Tensor) -> torch.Tensor:
        m = mask.to(nbr.dtype).unsqueeze(-1)
        return torch.cat([nbr * m, m], dim=-1).flatten(-2)


#: Encoder names, and old names still accepted (the shipped attention-free weights record
#: ``mlp``).
ENCODERS = ("gat", "gat-sigmoid", "entity", "flatten")
ENCODER_ALIASES = {"mlp": "flatten"}


def make_encoder(kind: str, self_dim: int, nbr_dim: int, n_max: int) -> nn.Module:
    """``gat`` | ``gat-sigmoid`` (the paper's plain sigmoid) | ``entity`` | ``flatten``
    (alias ``mlp``)."""
    if kind == "gat":
        return GATEncoder(self_dim, nbr_dim)
    if kind == "gat-sigmoid":
        return GATEncoder(self_dim, nbr_dim, centered=False)
    if kind == "entity":
        return EntityAttentionEncoder(self_dim, nbr_dim)
    kind = ENCODER_ALIASES.get(kind, kind)
    if kind == "flatten":
        return FlattenEncoder(nbr_dim, n_max)
    raise ValueError(f"unknown encoder {kind!r} ({' | '.join(ENCODERS)})")
