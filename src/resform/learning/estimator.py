"""A link estimator learned by supervised regression, and the displacement law that uses it.

``est-displacement`` (issue 13): the paper's displacement law, fed in the jammed mode by a
learned estimate of the blanked leader data instead of the blanked zeros. The estimator is
the encoder + linear *link readout* of the shipped GAT (:class:`EncodedMLP` with ``fuse =
"estimate"``; only its trunk is unused), trained with no RL: the squared error of its
estimate of the six link fields of o1 (slot error ``p_i - p_1 - p*_1i`` and leader velocity
``v_1``) against the simulator's privileged values (``core.link_truth``), from the input a
jammed follower sees (o1 blanked, every sensed neighbour) — the loss the GAT's auxiliary
term minimises (:meth:`EncodedMLP.link_estimate_loss`).

Training, every detail here:
1. Data. ``n_envs`` environments of the training scenario run ``episodes`` episodes under
   the learning-free ``nbr-displacement`` law with Gaussian action noise
   (``behaviour_noise``), so the formation is kept roughly as a good controller keeps it and
   its errors are varied. Every follower-step with at least one sensed neighbour is a sample
   (all followers, jammed or not: the estimator trains on every follower's data).
2. Normalisation. The running norms of o1 and of the neighbour rows are fitted once on
   the whole data set, then frozen.
3. Fit. Adam, ``epochs`` passes over the shuffled samples in minibatches of ``batch_size``;
   a tenth of the environments (``holdout``) is held out and its loss reported.

No selection is made on any evaluation mission: one recipe, written here.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import torch
from pydantic import BaseModel, ConfigDict, ValidationError

from resform.control.classical import AccelerationController
from resform.learning.checkpoint import load_policy_file
from resform.learning.config import ConfigError, Encoder, _f
from resform.learning.locate import CheckpointError, shipped_dir
from resform.learning.networks import LINK_FIELDS, EncodedMLP
from resform.learning.policies import fit_neighbour_buffer
from resform.provenance import write_provenance
from resform.simulation.core import SimParams, link_truth, reset, step
from resform.simulation.observation import Measurements, PolicyObservation, policy_observation
from resform.simulation.scenario import Scenario, load_scenario

ESTIMATOR_FILE = "estimator.safetensors"


class EstimatorConfig(BaseModel):
    """Supervised training of the link estimator (``resform train-estimator``)."""

    model_config = ConfigDict(extra="forbid", strict=True, validate_assignment=True,
                              allow_inf_nan=False)

    scenario: str = _f("train-tilt30", "training scenario (built-in name or TOML file)",
                       min_length=1)
    encoder: Encoder = _f("gat", "neighbour encoder of the estimator: gat | entity | flatten")
    seed: int = _f(0, "seed of the data and of the initial weights", ge=0)
    n_envs: int = _f(64, "environments rolled for the data", ge=2, le=65_536)
    episodes: int = _f(2, "episodes per environment", ge=1, le=1000)
    behaviour_noise: float = _f(0.1, "std of the Gaussian noise on the behaviour law's "
                                "normalised actions", ge=0.0, le=1.0)
    epochs: int = _f(10, "passes over the data", ge=1, le=1000)
    batch_size: int = _f(1024, "minibatch size (samples)", ge=1, le=10**7)
    lr: float = _f(1e-3, "Adam learning rate", gt=0.0, le=1.0)
    holdout: float = _f(0.1, "fraction of the environments held out for the reported loss",
                        ge=0.0, lt=1.0)


def estimator_config(d: dict) -> EstimatorConfig:
    """A checked config (``ConfigError`` naming the field)."""
    try:
        return EstimatorConfig.model_validate(d)
    except ValidationError as exc:
        e = exc.errors()[0]
        raise ConfigError(f"estimator config field '{'.'.join(map(str, e['loc']))}': "
                          f"{e['msg']}") from None


@torch.inference_mode()
def collect(cfg: EstimatorConfig) -> dict[str, torch.Tensor]:
    """The samples: ``self [S, 10]`` true o1 (link up), ``nbr [S, M, 6]``, ``mask [S, M]``,
    and ``env [S]`` (the environment each came from, for the hold-out split)."""
    from resform.control.classical import NeighbourDisplacementController

    scen = load_scenario(cfg.scenario)
    params = SimParams.from_scenario(scen)
    gen = torch.Generator().manual_seed(cfg.seed)
    behaviour = NeighbourDisplacementController(scen)
    B, F = cfg.n_envs, scen.n_followers
    rows: dict[str, list[torch.Tensor]] = {"self": [], "nbr": [], "mask": [], "env": []}
    env_id = torch.arange(B)[:, None].expand(B, F)
    for _ in range(cfg.episodes):
        out = reset(params, B, gen)
        for _ in range(scen.episode_steps):
            truth = link_truth(params, out.state, out.meas)
            keep = truth.nbr_mask.any(dim=-1)  # [B, F]
            rows["self"].append(truth.self_obs[keep])
            rows["nbr"].append(truth.nbr_obs[keep])
            rows["mask"].append(truth.nbr_mask[keep])
            rows["env"].append(env_id[keep])
            act = behaviour(out.meas)
            if cfg.behaviour_noise:
                act = act + cfg.behaviour_noise * torch.randn(act.shape, generator=gen)
            out = step(params, out.state, act.clamp(-1.0, 1.0))
    return {k: torch.cat(v) for k, v in rows.items()}


def train_estimator(cfg: EstimatorConfig, out: Path, progress: bool = True) -> dict[str, Any]:
    """Collect, fit and save ``out/estimator.safetensors`` (weights and metadata: the config,
    the losses, the scenario's ``n_max``). Returns the metadata as a dict."""
    from tqdm import trange

    from resform.learning.checkpoint import FORMAT, _save
    from resform.simulation.scenario import load_scenario as _load

    out = Path(out)
    if (out / ESTIMATOR_FILE).exists():
        raise FileExistsError(f"{out / ESTIMATOR_FILE} exists; choose another --out")
    t0 = time.perf_counter()
    torch.manual_seed(cfg.seed)
    n_max = _load(cfg.scenario).n_max
    data = collect(cfg)
    n_hold = int(round(cfg.holdout * cfg.n_envs))
    hold = data["env"] < n_hold
    train = {k: v[~hold] for k, v in data.items()}
    test = {k: v[hold] for k, v in data.items()}
    net = EncodedMLP(cfg.encoder, n_max, 1, hidden=1, normalize=True, fuse="estimate")
    net.update_normalizer(train["self"], train["nbr"], train["mask"])
    opt = torch.optim.Adam([p for n, p in net.named_parameters() if not n.startswith("trunk")],
                           lr=cfg.lr)
    S = train["self"].shape[0]
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    losses = []
    for _ in trange(cfg.epochs, desc="estimator", disable=not progress, unit="epoch"):
        perm = torch.randperm(S, generator=gen)
        total = 0.0
        for i in range(0, S, cfg.batch_size):
            idx = perm[i:i + cfg.batch_size]
            loss = net.link_estimate_loss(train["self"][idx], train["nbr"][idx],
                                          train["mask"][idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * idx.numel()
        losses.append(total / S)
    net.eval()
    with torch.no_grad():
        held = (float(net.link_estimate_loss(test["self"], test["nbr"], test["mask"]))
                if n_hold else None)
    for x in [*losses, held]:
        if x is not None and not math.isfinite(x):
            raise ValueError(f"estimator: the loss is {x}, not finite; nothing saved")
    meta = {"kind": "link-estimator", "encoder": cfg.encoder, "n_max": n_max,
            "config": cfg.model_dump(), "samples": S, "train_loss": losses,
            "holdout_loss": held, "wall_s": round(time.perf_counter() - t0, 1)}
    out.mkdir(parents=True, exist_ok=True)
    _save({k: v for k, v in net.state_dict().items() if not k.startswith("trunk")},
          out / ESTIMATOR_FILE, {"format": FORMAT, "meta": json.dumps(meta)})
    (out / "meta.json").write_text(json.dumps(meta, indent=1))
    write_provenance(out, started=time.time() - meta["wall_s"])  # the code that fitted it
    return meta


def load_estimator(path: str | Path | None = None) -> tuple[EncodedMLP, dict]:
    """The estimator in ``path`` (a directory or the file; default the shipped one), eval
    mode. A missing, truncated or foreign file is a :class:`CheckpointError`."""
    p = Path(path) if path is not None else shipped_dir() / "est-displacement"
    f = p / ESTIMATOR_FILE if p.is_dir() else p
    if not f.is_file():
        raise CheckpointError(f"link estimator: no {ESTIMATOR_FILE} at {p}")
    tensors, raw = load_policy_file(f)
    try:
        meta = json.loads(raw["meta"])
        if meta.get("kind") != "link-estimator":
            raise KeyError("kind")
        net = EncodedMLP(meta["encoder"], int(meta["n_max"]), 1, hidden=1, normalize=True,
                         fuse="estimate")
        missing, unexpected = net.load_state_dict(tensors, strict=False)
    except (KeyError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{f}: not a resform link estimator ({exc})") from None
    if unexpected or any(not k.startswith("trunk") for k in missing):
        raise CheckpointError(f"{f}: weights do not match the estimator "
                              f"(missing {missing}, unexpected {unexpected})")
    return net.eval(), meta


class EstimatorDisplacementController(AccelerationController):
    """``est-displacement``: linked, the displacement law; jammed with at least one sensed
    neighbour, the same law on the learned estimate of the slot error and the leader's
    velocity (its acceleration taken as zero); jammed and alone, it coasts (zero
    acceleration), as ``nbr-displacement`` does."""

    name = "est-displacement"

    def __init__(self, scenario: Scenario, path: str | Path | None = None) -> None:
        super().__init__(scenario)
        self.net, self.meta = load_estimator(path)
        self.n_max = int(self.meta["n_max"])
        norm = self.net.norm_self
        self._mean = norm.mean[LINK_FIELDS].clone()
        self._std = torch.sqrt(norm.var[LINK_FIELDS] + 1e-6)
        self._obs: PolicyObservation | None = None

    @torch.inference_mode()
    def estimate(self, obs: PolicyObservation) -> torch.Tensor:
        """``[B, F, 6]`` the estimated link fields (slot error, leader velocity), raw units,
        from the blanked o1 and the neighbour buffer (fitted to the trained ``n_max``)."""
        nbr, mask = fit_neighbour_buffer(obs.nbr_obs, obs.nbr_mask, self.n_max)
        keep = torch.ones(obs.self_obs.shape[-1])
        keep[LINK_FIELDS.start:LINK_FIELDS.stop + 1] = 0.0
        so, nb = self.net._normalized(obs.self_obs * keep, nbr, mask)
        est = self.net.link_readout(self.net._encode(so, nb, mask)[1])
        return est * self._std + self._mean

    def acceleration(self, meas: Measurements) -> torch.Tensor:
        linked = self.leader_terms(meas) - self.kp * (meas.leader_rel - meas.offsets)
        obs = self._obs if self._obs is not None else policy_observation(meas)
        est = self.estimate(obs)
        jammed = -self.kv * (meas.ego_vel - est[..., 3:6]) - self.kp * est[..., 0:3]
        alone = ~meas.nbr_mask.any(dim=-1, keepdim=True)
        jammed = torch.where(alone, torch.zeros_like(jammed), jammed)
        return torch.where(meas.link_up.unsqueeze(-1), linked, jammed)

    def __call__(self, meas: Measurements, obs: PolicyObservation | None = None
                 ) -> torch.Tensor:
        self._obs = obs  # the observation the simulator already built, if given
        try:
            return super().__call__(meas, obs)
        finally:
            self._obs = None
