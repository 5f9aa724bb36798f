"""Probe how jammed and linked decisions pull on a PPO checkpoint (docs/design.md).

For a few fresh rollouts of the checkpoint's policy on the training scenario it prints,
split by decision mode (jammed = the link flag of the observation the decision was taken on
is down, the one definition of resform.learning.ppo):
the advantages' standard deviation, and the norm and cosine of the policy-gradient term
of the PPO loss on the actor's trunk (``-(logp * adv).sum() / N`` over each mode's samples,
advantages normalised over the whole buffer as in training).

    .venv/bin/python scripts/probe_mode_gradients.py \
        --checkpoint runs/shipped/runs/gat_seed0/checkpoints/step_001499136 [--rollouts 3]

The network and training options come from the run's ``config.json`` (two levels above a
checkpoint directory, one above ``final``); ``--encoder`` is the fallback when there is
none. The policy's std is the one it explored with at that step (``std_final``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from resform.learning.checkpoint import load_policy_file
from resform.learning.config import PPOConfig
from resform.learning.networks import LINK_FLAG
from resform.learning.ppo import build_trainer, compute_gae, gaussian_log_prob
from resform.learning.runs import load_run_config


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--encoder", default="gat",
                    help="the checkpoint's encoder when its run has no config.json")
    ap.add_argument("--checkpoint", required=True, help="directory with policy.safetensors")
    ap.add_argument("--rollouts", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    ckpt = Path(args.checkpoint)
    found = [p for p in (ckpt.parent, ckpt.parent.parent) if (p / "config.json").is_file()]
    if found:
        cfg = load_run_config(found[0]).replace(seed=args.seed)
    else:
        cfg = PPOConfig(encoder=args.encoder, seed=args.seed)
    tr = build_trainer(cfg)
    tensors, meta = load_policy_file(ckpt / "policy.safetensors")
    tr.update = int(meta.get("steps", 0)) // tr.update_size  # the std schedule's position
    tr.actor.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("actor.")})
    tr.critic.load_state_dict({k[7:]: v for k, v in tensors.items() if k.startswith("critic.")})
    trunk = list(tr.actor.net.trunk.parameters())
    for _ in range(args.rollouts):
        buf = tr.collect()
        adv, _ = compute_gae(buf["reward"], buf["value"], buf["next_value"], buf["cut"],
                             tr.cfg.gamma, tr.cfg.gae_lambda)
        flat = {k: v.reshape(-1, *v.shape[2:]) for k, v in buf.items()}
        adv = adv.reshape(-1)
        jammed = flat["self_obs"][:, LINK_FLAG] == 0
        std_j, std_l = float(adv[jammed].std()), float(adv[~jammed].std())
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        grads = []
        for sel in (jammed, ~jammed):
            mean = tr.actor(flat["self_obs"][sel], flat["nbr_obs"][sel], flat["nbr_mask"][sel],
                            tr.law_constants())
            logp = gaussian_log_prob(mean, tr.exploration_log_std(), flat["action"][sel])
            loss = -(logp * adv[sel]).sum() / adv.numel()
            g = torch.autograd.grad(loss, trunk)
            grads.append(torch.cat([x.reshape(-1) for x in g]))
        cos = float(torch.nn.functional.cosine_similarity(grads[0], grads[1], dim=0))
        print(f"jammed fraction {float(jammed.float().mean()):.3f}  advantage std jammed "
              f"{std_j:.3e} linked {std_l:.3e}  trunk gradient norm jammed "
              f"{float(grads[0].norm()):.3e} linked {float(grads[1].norm()):.3e}  "
              f"cosine {cos:+.3f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
