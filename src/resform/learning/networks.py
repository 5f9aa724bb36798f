"""Actor and critic: ``MLP(o1 || encoder(o1, o2, mask))`` with two 256-unit ReLU layers.

The actor's output is ``tanh``-bounded (4 = velocity command xyz + yaw rate, normalised to
[-1, 1]) and is the mean of a Gaussian with a state-independent log-std (ML-Agents
style). The critic has the same trunk shape, its own encoder and one output. The
attention-free baselines use the ``flatten`` encoder (old name ``mlp``).

``fuse`` chooses how the encoder meets o1 (:class:`EncodedMLP`): the paper's concat, or
(ours) the link estimator of docs/design.md, where the encoder's link readout estimates the
jammed follower's blanked link fields and the trunk acts on them; the shipped GAT uses
``fuse = "estimate"`` (trunk ``MLP(o1*)``).

Shapes: self_obs ``[..., 10]``, nbr ``[..., M, 6]``, mask ``[..., M]`` bool;
actor mean ``[..., 4]``; critic value ``[...]``.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

from resform.control.classical import KP, KV
from resform.learning.encoders import make_encoder
from resform.simulation.core import ACTION_DIM, velocity_time_constant
from resform.simulation.memory import ACC_DIM, AGE_SCALE, MEMORY_DIM
from resform.simulation.observation import OBS_NBR_DIM, OBS_SELF_DIM
from resform.simulation.scenario import Scenario


def mlp(in_dim: int, hidden: int, out_dim: int, layers: int = 2) -> nn.Sequential:
    mods: list[nn.Module] = []
    d = in_dim
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.ReLU()]
        d = hidden
    mods.append(nn.Linear(d, out_dim))
    return nn.Sequential(*mods)


class RunningNorm(nn.Module):
    """Observation normaliser (ML-Agents' ``normalize``): ``clip((x - mean) / std, +-5)``.

    Statistics are buffers (saved with the weights, constants in an ONNX export), updated
    from rollouts with Chan's parallel mean/variance formula; rows where ``mask`` is False
    (neighbour padding) neither update them nor leave zero after normalisation.
    """

    def __init__(self, dim: int, clip: float = 5.0) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.zeros(()))
        self.clip = clip

    @torch.no_grad()
    def update(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        x = x.reshape(-1, x.shape[-1])
        if mask is not None:
            x = x[mask.reshape(-1)]
        n = x.shape[0]
        if n == 0:
            return
        b_mean, b_var = x.mean(0), x.var(0, unbiased=False)
        tot = self.count + n
        delta = b_mean - self.mean
        self.mean += delta * n / tot
        self.var.copy_((self.var * self.count + b_var * n + delta**2 * self.count * n / tot)
                       / tot)
        self.count.copy_(tot)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return ((x - self.mean) / torch.sqrt(self.var + 1e-6)).clamp(-self.clip, self.clip)


#: o1 columns that come over the leader link (slot error, leader velocity) and the link
#: flag (docs/observation.md). A follower's decision is *jammed* when this flag of the
#: observation it acts on is down: that is all the policy knows of the attack.
LINK_FIELDS = slice(3, 9)
LINK_FLAG = 9
#: With ``memory``, o1 carries the leader memory's columns after these
#: (:mod:`resform.simulation.memory`): remembered slot error and leader velocity, age.
MEMORY_COLUMNS = slice(OBS_SELF_DIM, OBS_SELF_DIM + MEMORY_DIM)
MEMORY_AGE = OBS_SELF_DIM + MEMORY_DIM - 1
#: With ``leader_acc``, the leader acceleration's three columns come after the memory's.
ACC_COLUMNS = slice(OBS_SELF_DIM + MEMORY_DIM, OBS_SELF_DIM + MEMORY_DIM + ACC_DIM)
FUSE_MODES = ("concat", "estimate")
#: How the leader memory enters the actor (``memory_fuse``).
MEMORY_FUSES = ("trunk", "gate")


class EncodedMLP(nn.Module):
    """The trunk ``MLP`` on o1 and the encoder output, on normalised inputs (identity until
    updated, and always when ``normalize`` is False).

    ``fuse`` (how the encoder output s' meets o1):
        ``"concat"``: the paper's ``MLP(o1 || s')``.
        ``"estimate"`` (ours): the encoder is a state estimator and the trunk a controller
        of o1 alone, ``MLP(o1*)``. The *link readout* ``F`` is a linear map of the
        encoder's attention aggregate (:meth:`GATEncoder.forward_with_aggregate`; the
        output s' for the other encoders) to the six link fields. A jammed follower with
        at least one neighbour acts on ``o1* = [v_i, F agg, 1]``: the link fields replaced
        by the estimate and the link flag up, i.e. exactly as a linked follower would on
        those values; one without neighbours keeps its blanked o1 (flag down). Measured
        (docs/design.md): a jammed follower fed the true link fields through a flag-down
        input tracked 1.5-4x worse than through the linked path, so the jammed mode
        reuses the linked controller.

    ``memory`` (ours, issue 14): o1 carries the leader memory's seven columns
    (``[B, F, 17]``, :mod:`resform.simulation.memory`), which the trunk sees. The encoder
    sees the first ten only, as without memory. With ``estimate`` the link readout becomes
    a small MLP of the encoder feature *and* the memory columns, so that it can weigh the
    dead-reckoned leader data against the neighbours' by the memory's age, and it also
    serves jammed followers with no neighbour but a remembered sample
    (``memory_fuse = "trunk"``).

    ``memory_fuse = "gate"`` (ours, issue 14, needs ``estimate``): the memory enters the
    link estimate only, and the trunk sees o1's ten columns, exactly as without memory. A
    jammed row's estimate is

        est = g m + (1 - g) F agg,    g = sigmoid(W_g [agg, age feature] + b_g)  in (0, 1)^6

    with ``m`` the remembered link fields (o1[10:16], in the link fields' normalised units)
    and ``F agg`` the neighbour readout of the memoryless head; ``g`` is forced to 1 on a row
    with a memory and no neighbour (it flies the dead-reckoned sample, as
    ``pred-displacement`` does) and to 0 on a row with no memory. The trunk then acts on
    ``o1*`` as above. Shapes: agg ``[..., H]``, m and est ``[..., 6]``.

    ``leader_acc`` (ours, issue 14, needs ``memory``): o1 carries three more columns after
    the memory's, the leader acceleration the follower knows
    (:func:`resform.simulation.memory.acceleration`: the link's, or the remembered or relayed
    turn's), ``[B, F, 20]``. The trunk sees them (gated: o1*'s ten columns and these
    three); the encoder and the link readout do not.
    """

    def __init__(self, encoder: str, n_max: int, out_dim: int, hidden: int = 256,
                 normalize: bool = True, fuse: str = "concat", memory: bool = False,
                 memory_fuse: str = "trunk", leader_acc: bool = False) -> None:
        super().__init__()
        if leader_acc and not memory:
            raise ValueError("leader_acc needs memory (its columns come after the memory's)")
        if fuse not in FUSE_MODES:
            raise ValueError(f"fuse must be one of {FUSE_MODES}, not {fuse!r}")
        if memory_fuse not in MEMORY_FUSES:
            raise ValueError(f"memory_fuse must be one of {MEMORY_FUSES}, not {memory_fuse!r}")
        self.gated = memory and memory_fuse == "gate"
        if self.gated and fuse != "estimate":
            raise ValueError("memory_fuse = 'gate' needs fuse = 'estimate' (it gates the "
                             "link estimate)")
        self.fuse = fuse
        self.memory = memory
        self.normalize = normalize
        self.leader_acc = leader_acc
        self.self_dim = OBS_SELF_DIM + (MEMORY_DIM if memory else 0) + (
            ACC_DIM if leader_acc else 0)
        self.norm_self = RunningNorm(self.self_dim)
        self.norm_nbr = RunningNorm(OBS_NBR_DIM)
        self.encoder = make_encoder(encoder, OBS_SELF_DIM, OBS_NBR_DIM, n_max)
        trunk_in = ((OBS_SELF_DIM + (ACC_DIM if leader_acc else 0) if self.gated
                     else self.self_dim)
                    + (0 if fuse == "estimate" else self.encoder.out_dim))
        self.trunk = mlp(trunk_in, hidden, out_dim)
        n_link = LINK_FIELDS.stop - LINK_FIELDS.start
        self.link_readout: nn.Module | None = None
        self.memory_gate: nn.Linear | None = None
        if fuse == "estimate":
            self.link_readout = (mlp(self.encoder.out_dim + MEMORY_DIM, 64, n_link, layers=1)
                                 if memory and not self.gated
                                 else nn.Linear(self.encoder.out_dim, n_link))
        if self.gated:
            self.memory_gate = nn.Linear(self.encoder.out_dim + 1, n_link)

    def _load_from_state_dict(self, state_dict: dict, prefix: str, *args: Any) -> None:
        # the link readout was called ``fill`` when the shipped weights were saved
        for key in [k for k in state_dict if k.startswith(prefix + "fill.")]:
            state_dict[prefix + "link_readout." + key[len(prefix) + 5:]] = state_dict.pop(key)
        super()._load_from_state_dict(state_dict, prefix, *args)

    def _normalized(self, self_obs: torch.Tensor, nbr: torch.Tensor,
                    mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Both inputs normalised (padding rows kept zero); unchanged without ``normalize``."""
        if not self.normalize:
            return self_obs, nbr
        return self.norm_self(self_obs), self.norm_nbr(nbr) * mask.unsqueeze(-1).to(nbr.dtype)

    def _encode(self, self_obs: torch.Tensor, nbr: torch.Tensor,
                mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The encoder output and what the link readout reads (see ``fuse``).

        In training mode the encoder runs only on the rows that have a neighbour: every
        encoder gives exactly zero on a row with none, and in the dual-mode observation
        (link up: no neighbour rows) that is about 98 % of the training rows. Evaluation
        mode (``.eval()``, what evaluation, flight and ONNX export use) runs it on every row
        with static shapes; both give the same values (``tests/test_gat.py``)."""
        if not self.training:
            return self._encode_rows(self_obs, nbr, mask)
        lead = mask.shape[:-1]
        so = self_obs.reshape(-1, self_obs.shape[-1])
        nb = nbr.reshape(-1, *nbr.shape[-2:])
        mk = mask.reshape(-1, mask.shape[-1])
        rows = mk.any(dim=-1).nonzero().squeeze(-1)
        enc_r, feat_r = self._encode_rows(so[rows], nb[rows], mk[rows])
        enc = enc_r.new_zeros(mk.shape[0], enc_r.shape[-1]).index_copy(0, rows, enc_r)
        feat = (enc if feat_r is enc_r else
                feat_r.new_zeros(mk.shape[0], feat_r.shape[-1]).index_copy(0, rows, feat_r))
        return enc.reshape(*lead, -1), feat.reshape(*lead, -1)

    def _encode_rows(self, self_obs: torch.Tensor, nbr: torch.Tensor,
                     mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self_obs = self_obs[..., :OBS_SELF_DIM]  # the memory columns are not the encoder's
        if self.fuse == "estimate" and hasattr(self.encoder, "forward_with_aggregate"):
            return self.encoder.forward_with_aggregate(self_obs, nbr, mask)
        enc = self.encoder(self_obs, nbr, mask)
        return enc, enc

    def update_normalizer(self, self_obs: torch.Tensor, nbr: torch.Tensor,
                          mask: torch.Tensor) -> None:
        if self.normalize:
            self.norm_self.update(self_obs)
            self.norm_nbr.update(nbr, mask)

    def forward(self, self_obs: torch.Tensor, nbr: torch.Tensor, mask: torch.Tensor,
                with_link: bool = False) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """The trunk's output ``[..., out_dim]``; with ``with_link`` also the link fields
        (slot error, leader velocity) ``[..., 6]`` in raw units that the trunk acts on: the
        observed ones, or with ``estimate`` the readout's estimate on the rows it fills."""
        raw = self_obs
        link = self_obs[..., LINK_FLAG:LINK_FLAG + 1]  # raw 1 / 0, before normalisation
        source = self._has_source(self_obs, mask)
        self_obs, nbr = self._normalized(self_obs, nbr, mask)
        enc, feat = self._encode(self_obs, nbr, mask)
        fields = raw[..., LINK_FIELDS]
        if self.link_readout is not None:
            est = self._readout(feat, self_obs, raw, mask)
            trunk_obs = self_obs
            if self.gated:  # o1's ten columns (and the leader acceleration's three)
                trunk_obs = (torch.cat([self_obs[..., :OBS_SELF_DIM], self_obs[..., ACC_COLUMNS]],
                                       dim=-1) if self.leader_acc
                             else self_obs[..., :OBS_SELF_DIM])
            out = self.trunk(self._estimated_self_obs(trunk_obs, est, link, source))
            if with_link:
                if self.normalize:  # back to raw units (the estimate itself is not clipped)
                    est = (est * torch.sqrt(self.norm_self.var[LINK_FIELDS] + 1e-6)
                           + self.norm_self.mean[LINK_FIELDS])
                use = (1.0 - link) * source
                fields = (1.0 - use) * fields + use * est
        else:
            out = self.trunk(torch.cat([self_obs, enc], dim=-1))
        return (out, fields) if with_link else out

    def _has_source(self, raw_self: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``[..., 1]`` 1.0 where the estimate has something to go on: a neighbour, or (with
        ``memory``) a remembered link sample (raw age feature below 1)."""
        has = mask.any(dim=-1, keepdim=True)
        if self.memory:
            has = has | (raw_self[..., MEMORY_AGE:MEMORY_AGE + 1] < 1.0)
        return has.to(raw_self.dtype)

    def _readout(self, feat: torch.Tensor, self_obs: torch.Tensor, raw_self: torch.Tensor,
                 mask: torch.Tensor) -> torch.Tensor:
        """The link-field estimate ``[..., 6]`` in o1's normalised units, from the encoder
        feature and (with ``memory``) the memory columns of ``self_obs`` (normalised) or,
        gated, of ``raw_self``."""
        assert self.link_readout is not None
        if not self.memory:
            return self.link_readout(feat)
        if not self.gated:
            return self.link_readout(torch.cat([feat, self_obs[..., MEMORY_COLUMNS]], dim=-1))
        assert self.memory_gate is not None
        age = raw_self[..., MEMORY_AGE:MEMORY_AGE + 1]
        remembered = raw_self[..., MEMORY_COLUMNS.start:MEMORY_AGE]
        if self.normalize:  # into the units of the link fields the estimate replaces
            remembered = ((remembered - self.norm_self.mean[LINK_FIELDS])
                          / torch.sqrt(self.norm_self.var[LINK_FIELDS] + 1e-6)
                          ).clamp(-self.norm_self.clip, self.norm_self.clip)
        g = torch.sigmoid(self.memory_gate(torch.cat([feat, age], dim=-1)))
        known = (age < 1.0).to(g.dtype)
        has_nbr = mask.any(dim=-1, keepdim=True).to(g.dtype)
        g = known * (has_nbr * g + (1.0 - has_nbr))  # 1: memory alone, 0: neighbours alone
        return g * remembered + (1.0 - g) * self.link_readout(feat)

    def _estimated_self_obs(self, self_obs: torch.Tensor, est: torch.Tensor,
                            link: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        """``o1*`` of the ``estimate`` fusion (normalised units): rows that are jammed and
        have a source (:meth:`_has_source`) get the estimate in the link fields and the
        flag up."""
        use = (1.0 - link) * source  # [..., 1]
        flag_up = torch.ones_like(link)
        if self.normalize:  # the normalised value of a raised flag
            ones = self_obs.new_ones(self.self_dim)  # o1 may be cut to ten columns (gate)
            flag_up = self.norm_self(ones)[LINK_FLAG:LINK_FLAG + 1].expand_as(link)
        fields = (1.0 - use) * self_obs[..., LINK_FIELDS] + use * est
        flag = (1.0 - use) * self_obs[..., LINK_FLAG:LINK_FLAG + 1] + use * flag_up
        return torch.cat([self_obs[..., :LINK_FIELDS.start], fields, flag,
                          self_obs[..., LINK_FLAG + 1:]], dim=-1)

    def link_estimate_loss(self, true_self: torch.Tensor, nbr: torch.Tensor,
                           mask: torch.Tensor) -> torch.Tensor:
        """Auxiliary loss of the link readout (ours, ``PPOConfig.aux_coef``): the squared
        error of the link-field estimate ``F agg`` against the true link fields, both in
        normalised units, as if every follower were jammed.

        Args:
            true_self: ``[..., 10]`` o1 with the link up (the true slot error and leader
                velocity; :func:`resform.simulation.core.link_truth`).
            nbr, mask: ``[..., M, 6]`` / ``[..., M]`` every sensed neighbour (no dual-mode
                masking), raw.

        Returns the mean over the samples with at least one neighbour of the summed squared
        error over the 6 link fields (0 when no sample has a neighbour). The encoder's input
        is o1 blanked as the attack blanks it, so the estimator trains on the input a
        jammed follower sees, from every follower's data.
        """
        if self.link_readout is None:
            raise ValueError("link_estimate_loss needs fuse = 'estimate' (a link readout)")
        keep = torch.ones(true_self.shape[-1], dtype=true_self.dtype, device=true_self.device)
        keep[LINK_FIELDS.start:LINK_FLAG + 1] = 0.0  # slot error, leader velocity, flag
        raw = true_self * keep
        if self.memory:
            # A linked row's memory is the truth itself (age 0): shown it, the readout
            # would learn to copy. Such rows train the neighbour estimate as if jammed
            # with nothing remembered; the really jammed rows (age > 0) train the blend.
            fresh = true_self[..., MEMORY_AGE:MEMORY_AGE + 1] == 0.0
            empty = torch.zeros_like(raw[..., MEMORY_COLUMNS])
            empty[..., -1] = 1.0
            raw = torch.cat([raw[..., :OBS_SELF_DIM],
                             torch.where(fresh, empty, raw[..., MEMORY_COLUMNS]),
                             raw[..., MEMORY_COLUMNS.stop:]], dim=-1)  # (leader_acc's)
        target = (self.norm_self(true_self) if self.normalize else true_self)[..., LINK_FIELDS]
        has = self._has_source(raw, mask).squeeze(-1)
        blanked, nbr = self._normalized(raw, nbr, mask)
        est = self._readout(self._encode(blanked, nbr, mask)[1], blanked, raw, mask)
        sq = ((est - target) ** 2).sum(-1)
        return (sq * has).sum() / has.sum().clamp_min(1.0)


def displacement_action(ego_vel: torch.Tensor, link: torch.Tensor, law: torch.Tensor,
                        leader_acc: torch.Tensor | None = None) -> torch.Tensor:
    """The displacement law (eq. controller3) as a normalised action, exactly as
    :class:`resform.control.classical.AccelerationController` commands it:
    ``v_cmd = v_i + tau (a_1 - k_v (v_i - v_1) - k_p e_i)``, ``a = [clip(v_cmd / v_max), 0]``.
    Without ``leader_acc`` (o1 does not carry it) the feed-forward ``a_1`` is 0, which
    costs a steady slot error of ``|a_1| / k_p`` on a turning path (0.33 m at 2 m/s^2).

    Shapes: ego_vel ``[..., 3]``, link ``[..., 6]`` (slot error e_i, leader velocity v_1),
    law ``[4]`` or per row ``[..., 4]`` (tau, v_max, k_p, k_v; :func:`law_constants`),
    leader_acc ``[..., 3]`` -> ``[..., 4]``.
    """
    tau, v_max, kp, kv = law[..., 0:1], law[..., 1:2], law[..., 2:3], law[..., 3:4]
    err, v1 = link[..., 0:3], link[..., 3:6]
    a = -kv * (ego_vel - v1) - kp * err
    if leader_acc is not None:
        a = a + leader_acc
    v_cmd = ego_vel + tau * a
    return torch.cat([(v_cmd / v_max).clamp(-1.0, 1.0), torch.zeros_like(ego_vel[..., :1])],
                     dim=-1)


def reference_action(ego_vel: torch.Tensor, link: torch.Tensor, law: torch.Tensor,
                     leader_acc: torch.Tensor | None = None) -> torch.Tensor:
    """The velocity-reference law (ours, ``PPOConfig.residual_law = "reference"``) as a
    normalised action: ``v_cmd = v_1 + tau a_1 - e_i / (4 tau)``, ``a = [clip(v_cmd /
    v_max), 0]``.

    Through the velocity loop (``v' = (v_cmd - v) / tau``) the slot error obeys
    ``e'' + e' / tau + e / (4 tau^2) = 0``: critically damped, both poles at ``-1 / (2 tau)``
    (-5 /s for the point mass), with no steady error on a turning path when ``leader_acc``
    is given. Unlike the displacement law's ``v_i + tau a`` it commands an absolute
    velocity, so exploration noise on the action does not integrate into the velocity, and
    a held correction ``d`` costs a steady slot error of ``4 tau d v_max`` (0.024 m at
    ``d = 0.02``) instead of ``d v_max / (tau k_p)`` (0.1 m). ``ego_vel`` is unused (kept
    for the displacement law's signature).

    Shapes: as :func:`displacement_action`.
    """
    tau, v_max = law[..., 0:1], law[..., 1:2]
    err, v1 = link[..., 0:3], link[..., 3:6]
    v_cmd = v1 - err / (4.0 * tau)
    if leader_acc is not None:
        v_cmd = v_cmd + tau * leader_acc
    return torch.cat([(v_cmd / v_max).clamp(-1.0, 1.0), torch.zeros_like(ego_vel[..., :1])],
                     dim=-1)


def law_constants(tau: float, v_max: float) -> torch.Tensor:
    """A residual actor's law constants ``[4]``: (tau, v_max, k_p, k_v), the gains
    :mod:`resform.control.classical`'s. ``tau``: the drones' velocity-loop time constant
    (:func:`resform.simulation.core.velocity_time_constant`); ``v_max``: the speed the
    action is normalised by."""
    return torch.tensor([float(tau), float(v_max), KP, KV])


def scenario_law_constants(scen: Scenario) -> torch.Tensor:
    """:func:`law_constants` of ``scen``'s drones (``PPOConfig.law_per_scenario``): their
    velocity-loop time constant (:func:`~resform.simulation.core.velocity_time_constant`)
    and ``dynamics.v_max``."""
    return law_constants(velocity_time_constant(scen), scen.dynamics.v_max)


#: The laws a residual actor can build on (``PPOConfig.residual_law``).
RESIDUAL_LAWS = {"displacement": displacement_action, "reference": reference_action}
#: Where a residual actor's law reads a jammed follower's leader data
#: (``PPOConfig.residual_source``).
RESIDUAL_SOURCES = ("estimate", "memory")
#: Which followers a residual actor's learned correction acts on (``PPOConfig.correction``).
CORRECTIONS = ("always", "jammed", "stale")


class Actor(nn.Module):
    """Gaussian policy with tanh-bounded mean and state-independent log-std (the std PPO
    explores with is ``resform.learning.ppo.capped_log_std`` of it when the config sets
    ``std_final``).

    ``residual > 0`` (ours, ``PPOConfig.residual``): the mean is
    ``clip(displacement_action(o1*) + residual * tanh(net), +-1)``, the classical law on
    the link fields the trunk acts on (with ``fuse = "estimate"``, the readout's estimate
    on a jammed row; with ``leader_acc``, its feed-forward on o1's leader acceleration)
    plus a bounded learned correction; ``residual_law = "reference"``: the velocity-reference
    law of :func:`reference_action` instead. ``tau`` and ``v_max`` are the
    training scenario's (saved with the weights as the ``law`` buffer); the gains are
    :mod:`resform.control.classical`'s. :meth:`forward` and :meth:`law_on_observation`
    take other constants as ``law`` (``PPOConfig.law_per_scenario``: each scenario's own
    drones', :func:`law_constants`).
    """

    def __init__(self, encoder: str, n_max: int, hidden: int = 256,
                 init_log_std: float = math.log(1.0 / 3.0), normalize: bool = False,
                 residual: float = 0.0, tau: float = 0.1, v_max: float = 3.0,
                 residual_law: str = "displacement", residual_source: str = "estimate",
                 correction: str = "always", correction_age: float = 1.0,
                 **net_options: Any) -> None:
        """``net_options``: the :class:`EncodedMLP` options (``fuse``, ``memory``,
        ``memory_fuse``, ``leader_acc``). ``residual_source`` (``PPOConfig``): where the
        law reads a jammed follower's leader data, ``"estimate"`` (the link fields the
        trunk acts on) or ``"memory"`` (:meth:`law_on_observation`, the remembered or
        relayed fields, as ``relay-reference``). ``correction = "jammed"`` (``PPOConfig``):
        the learned correction acts on jammed followers only (link flag down); a linked one
        flies the law alone. ``correction = "stale"``: as ``"jammed"``, times the gate
        ``min(1, f / f(correction_age))`` of the memory's age feature ``f = age / (age + 5 s)``
        (1 with no sample yet): 0 on a fresh estimate, 1 from ``correction_age`` seconds."""
        super().__init__()
        self.net = EncodedMLP(encoder, n_max, ACTION_DIM, hidden, normalize, **net_options)
        self.log_std = nn.Parameter(torch.full((ACTION_DIM,), float(init_log_std)))
        self.residual = float(residual)
        if residual_law not in RESIDUAL_LAWS:
            raise ValueError(f"residual_law must be one of {tuple(RESIDUAL_LAWS)}, "
                             f"not {residual_law!r}")
        self.residual_law = residual_law
        if residual_source not in RESIDUAL_SOURCES:
            raise ValueError(f"residual_source must be one of {RESIDUAL_SOURCES}, "
                             f"not {residual_source!r}")
        if residual_source == "memory" and not self.net.memory:
            raise ValueError("residual_source 'memory' needs the leader memory (memory = true)")
        self.residual_source = residual_source
        if correction not in CORRECTIONS:
            raise ValueError(f"correction must be one of {CORRECTIONS}, not {correction!r}")
        self.correction = correction
        if correction == "stale" and not self.net.memory:
            raise ValueError("correction 'stale' reads the leader memory's age (memory = true)")
        if not correction_age > 0:
            raise ValueError(f"correction_age must be > 0 s, not {correction_age!r}")
        self.correction_age = float(correction_age)
        if self.residual > 0:
            self.register_buffer("law", law_constants(tau, v_max))

    def forward(self, self_obs: torch.Tensor, nbr: torch.Tensor, mask: torch.Tensor,
                law: torch.Tensor | None = None) -> torch.Tensor:
        """The deterministic (mean) action ``[..., 4]`` in [-1, 1]. ``law``: a residual
        actor's law constants ``[4]`` (or ``[..., 4]`` per row, :func:`law_constants`) in
        place of the saved ones (``self.law``)."""
        if self.residual <= 0:
            return torch.tanh(self.net(self_obs, nbr, mask))
        law = self.law if law is None else law
        if self.residual_source == "memory":
            out = self.net(self_obs, nbr, mask)
            base = self.law_on_observation(self_obs, law)
        else:
            out, link = self.net(self_obs, nbr, mask, with_link=True)
            acc = self_obs[..., ACC_COLUMNS] if self.net.leader_acc else None
            base = RESIDUAL_LAWS[self.residual_law](self_obs[..., 0:3], link, law, acc)
        corr = torch.tanh(out)
        if self.correction != "always":  # linked: the law alone, as precise as it is
            corr = corr * (self_obs[..., LINK_FLAG:LINK_FLAG + 1] < 0.5).to(corr.dtype)
        if self.correction == "stale":  # a fresh estimate: the law alone, as it is exact
            full = self.correction_age / (self.correction_age + AGE_SCALE)
            corr = corr * (self_obs[..., MEMORY_AGE:MEMORY_AGE + 1] / full).clamp(max=1.0)
        return (base + self.residual * corr).clamp(-1.0, 1.0)

    def law_on_observation(self, self_obs: torch.Tensor,
                           law: torch.Tensor | None = None) -> torch.Tensor:
        """The residual's law on o1's own leader data, without the network
        (``PPOConfig.law_refresh``): the link fields where linked; with ``memory``, the
        remembered (or relayed) fields where jammed (before any sample they are the blanked
        link fields, zeros; with ``memory_source = "relay-law"`` or ``"relay-sensed-law"``
        the blanked link's -p*_1i; with ``"relay-sensed-law"`` the link fields are the
        trusted estimate, :func:`resform.simulation.memory.with_memory`).

        Shapes: self_obs ``[..., D]`` (raw, as fed to :meth:`forward`), law as there
        -> ``[..., 4]``."""
        if self.residual <= 0:
            raise ValueError("law_on_observation: not a residual actor (residual = 0)")
        link = self_obs[..., LINK_FIELDS]
        if self.net.memory:
            remembered = self_obs[..., MEMORY_COLUMNS.start:MEMORY_AGE]
            jammed = self_obs[..., LINK_FLAG:LINK_FLAG + 1] < 0.5
            link = torch.where(jammed, remembered, link)
        acc = self_obs[..., ACC_COLUMNS] if self.net.leader_acc else None
        return RESIDUAL_LAWS[self.residual_law](self_obs[..., 0:3], link,
                                                self.law if law is None else law, acc)


class Critic(nn.Module):
    """State-value function with the actor's trunk shape and one output."""

    def __init__(self, encoder: str, n_max: int, hidden: int = 256,
                 normalize: bool = False, **net_options: Any) -> None:
        super().__init__()
        self.net = EncodedMLP(encoder, n_max, 1, hidden, normalize, **net_options)

    def forward(self, self_obs: torch.Tensor, nbr: torch.Tensor,
                mask: torch.Tensor) -> torch.Tensor:
        return self.net(self_obs, nbr, mask).squeeze(-1)


class QCritic(nn.Module):
    """Action-value Q(o, a) for SAC: the trunk takes the action too. Its observation inputs
    are normalised as :class:`EncodedMLP`'s (``normalize``, the same running norms); the
    action, already in [-1, 1], is not."""

    def __init__(self, encoder: str, n_max: int, hidden: int = 256,
                 normalize: bool = False) -> None:
        super().__init__()
        self.normalize = normalize
        self.norm_self = RunningNorm(OBS_SELF_DIM)
        self.norm_nbr = RunningNorm(OBS_NBR_DIM)
        self.encoder = make_encoder(encoder, OBS_SELF_DIM, OBS_NBR_DIM, n_max)
        self.trunk = mlp(OBS_SELF_DIM + self.encoder.out_dim + ACTION_DIM, hidden, 1)

    _normalized = EncodedMLP._normalized
    update_normalizer = EncodedMLP.update_normalizer

    def forward(self, self_obs: torch.Tensor, nbr: torch.Tensor, mask: torch.Tensor,
                action: torch.Tensor) -> torch.Tensor:
        self_obs, nbr = self._normalized(self_obs, nbr, mask)
        z = torch.cat([self_obs, self.encoder(self_obs, nbr, mask), action], dim=-1)
        return self.trunk(z).squeeze(-1)
