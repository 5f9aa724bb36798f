"""ONNX export of a trained actor's deterministic (mean) action.

The exported graph has three inputs and one output, batch dimension dynamic:

| name | shape | dtype | meaning |
| --- | --- | --- | --- |
| ``self_obs`` | ``[batch, 10]`` | float32 | normal observation o1 (``docs/observation.md``) |
| ``nbr_obs`` | ``[batch, N_max, 6]`` | float32 | padded neighbour buffer o2 |
| ``nbr_mask`` | ``[batch, N_max]`` | bool | True where a neighbour row is real |
| ``action`` | ``[batch, 4]`` | float32 | in [-1, 1]: v_cmd / v_max (xyz), yaw_rate / yaw_rate_max |

A residual actor trained with ``law_per_scenario`` has a fourth input, ``law`` ``[4]``
float32: its law's constants (tau, v_max, k_p, k_v;
:func:`resform.learning.networks.law_constants`), which the flight runtime fills from the
drones' ``control.law_tau`` (metadata ``law_input`` = 1, ``law_tau`` the training default).

The file is self-contained (weights embedded, no ``.onnx.data`` side file). Its metadata
(``metadata_props``) records the encoder, N_max, the decision period, the training
``v_max`` / ``yaw_rate_max`` the action is normalised by, the input layout version and
``weights_sha256``, the SHA-256 of the ``policy.safetensors`` it was exported from (the
flight runtime uses a ``policy.onnx`` found beside the weights only when it matches).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from resform.learning.locate import file_sha256, resolve_policy_file
from resform.learning.networks import Actor
from resform.learning.policies import load_actor
from resform.simulation.observation import OBS_NBR_DIM
from resform.simulation.scenario import Dynamics

INPUT_NAMES = ("self_obs", "nbr_obs", "nbr_mask")
LAW_INPUT = "law"
OUTPUT_NAME = "action"
LAYOUT_VERSION = "resform-obs-1"


class _MeanAction(torch.nn.Module):
    def __init__(self, actor: Actor) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, self_obs: torch.Tensor, nbr_obs: torch.Tensor,
                nbr_mask: torch.Tensor) -> torch.Tensor:
        return self.actor(self_obs, nbr_obs, nbr_mask)


class _MeanActionWithLaw(_MeanAction):
    def forward(self, self_obs: torch.Tensor, nbr_obs: torch.Tensor,  # type: ignore[override]
                nbr_mask: torch.Tensor, law: torch.Tensor) -> torch.Tensor:
        return self.actor(self_obs, nbr_obs, nbr_mask, law)


def export_onnx(policy: str | Path, out: str | Path, opset: int = 18) -> Path:
    """Export ``policy`` (shipped name, policy or run directory) to one ``.onnx`` file."""
    import onnx

    actor, meta = load_actor(policy)
    n_max = int(meta["n_max"])
    law_input = meta.get("law_per_scenario", "0") == "1"
    model = (_MeanActionWithLaw if law_input else _MeanAction)(actor).eval()
    b = 3
    # o1 is [10], or [17] for a policy with leader memory, [20] with its leader acceleration
    # too (those columns computed outside the network, by the runtime, with
    # resform.simulation.memory)
    example = (torch.zeros(b, actor.net.self_dim), torch.zeros(b, n_max, OBS_NBR_DIM),
               torch.zeros(b, n_max, dtype=torch.bool))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    batch = torch.export.Dim("batch", min=1, max=1 << 20)
    names, dynamic = list(INPUT_NAMES), [{0: batch}, {0: batch}, {0: batch}]
    if law_input:  # one set of constants for the whole batch
        example = (*example, actor.law.clone())
        names.append(LAW_INPUT)
        dynamic.append({})
    prog = torch.onnx.export(
        model, example, dynamo=True, opset_version=opset, input_names=names,
        output_names=[OUTPUT_NAME], dynamic_shapes=tuple(dynamic), optimize=True,
        verbose=False)
    proto = prog.model_proto
    dyn = Dynamics()
    info = {"encoder": meta["encoder"], "n_max": str(n_max), "algo": meta.get("algo", ""),
            "decision_period": meta.get("decision_period", "1"),
            "memory": meta.get("memory", "0"), "memory_fuse": meta.get("memory_fuse", "trunk"),
            "memory_source": meta.get("memory_source", "own"),
            "leader_acc": meta.get("leader_acc", "0"),
            "law_refresh": meta.get("law_refresh", "0"),
            "correction": meta.get("correction", "always"),
            "residual_law": meta.get("residual_law", "displacement") if actor.residual > 0 else "",
            "residual_source": (meta.get("residual_source", "estimate") if actor.residual > 0
                                else ""),
            "correction_age": meta.get("correction_age", "1.0"),
            "law_input": str(int(law_input)),
            "law_tau": repr(float(actor.law[0])) if actor.residual > 0 else "",
            "v_max": meta.get("v_max", str(dyn.v_max)),
            "yaw_rate_max": meta.get("yaw_rate_max", str(dyn.yaw_rate_max)),
            "layout": LAYOUT_VERSION, "source": str(policy),
            "weights_sha256": file_sha256(resolve_policy_file(policy))}
    del proto.metadata_props[:]
    for k, v in info.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save_model(proto, str(out), save_as_external_data=False)
    onnx.checker.check_model(str(out))
    return out


def onnx_metadata(path: str | Path) -> dict[str, str]:
    import onnx

    m = onnx.load(str(path), load_external_data=False)
    return {p.key: p.value for p in m.metadata_props}


def describe(path: str | Path) -> str:
    return json.dumps(onnx_metadata(path), indent=1)
