"""The flown policy: the exported actor (``resform export``) under onnxruntime, or a
learning-free law of :mod:`resform.control.laws`, and how ``policy.source`` becomes one
without torch.

:func:`resolve_policy_onnx` finds the file (a shipped policy's ``policy.onnx`` when it was
exported from exactly its weights, else a cached export, which needs torch);
:class:`OnnxPolicy` runs it, one batch of all followers per decision. :class:`LawPolicy`
flies a law (``policy.source = "relay-reference"``, ...) on the same measurements, with
its leader memory; :func:`load_flight_policy` picks one for a flight config.
``policy.source = "sep-<name>"`` flies ``name`` with the separation push
(:func:`separation_source`; the runtime adds it, :mod:`resform.deployment.formation`).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from resform.control.laws import KP, KV, LAWS, MemoryLaw, critical_gains
from resform.control.separation import SEP
from resform.deployment.errors import FlightError
from resform.deployment.flight_config import FlightConfig

__all__ = ["LawPolicy", "OnnxPolicy", "load_flight_policy", "resolve_policy_onnx",
           "separation_source"]


def separation_source(source: str) -> tuple[str, bool]:
    """``(inner source, separated)``: ``"sep-relay-reach"`` is ``("relay-reach", True)``;
    any other source is itself, unseparated, and so is an existing file or directory whose
    name starts with ``sep-`` (to fly it with the push: ``sep-sep-model.onnx``). One push
    only: ``"sep-sep-..."`` is refused unless ``sep-...`` is such a file."""
    src = str(source)
    if not src.startswith(SEP) or Path(src).expanduser().exists():
        return src, False
    inner = src[len(SEP):]
    if not inner or (inner.startswith(SEP) and not Path(inner).expanduser().exists()):
        raise FlightError(f"policy '{src}': {SEP}<name> takes one policy name or file "
                          f"after the prefix, once (e.g. '{SEP}relay-reach')")
    return inner, True


def _onnx_matches(path: Path, weights_sha256: str) -> bool:
    """``path`` is an export of the weights with this SHA-256 (its metadata says so)."""
    import onnx

    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception:  # noqa: BLE001 - a corrupt side file is simply not a match
        return False
    meta = {p.key: p.value for p in model.metadata_props}
    return meta.get("weights_sha256") == weights_sha256


def resolve_policy_onnx(source: str | Path, cache_dir: str | Path | None = None) -> Path:
    """An ``.onnx`` file for ``source``: the file itself; the ``policy.onnx`` beside the
    weights of a shipped name / policy directory / run when it was exported from exactly
    those weights (the shipped policies carry one, so flying them needs no torch); else an
    export (needs torch), cached by the weights' SHA-256 under ``cache_dir`` (default
    ``$XDG_CACHE_HOME/resform/onnx`` or ``~/.cache/resform/onnx``)."""
    from resform.learning.locate import file_sha256, resolve_policy_file

    src = Path(str(source)).expanduser()
    if src.suffix == ".onnx":
        if not src.is_file():
            raise FlightError(f"policy '{source}': no such .onnx file")
        return src
    try:
        weights = resolve_policy_file(str(source))
    except RuntimeError as exc:  # CheckpointError
        raise FlightError(f"policy '{source}': {exc}") from exc
    sha = file_sha256(weights)
    beside = weights.parent / "policy.onnx"
    if beside.is_file() and _onnx_matches(beside, sha):
        return beside
    if cache_dir is None:
        base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        cache_dir = Path(base) / "resform" / "onnx"
    cache = Path(cache_dir).expanduser()
    out = cache / f"{Path(str(source)).name or 'policy'}-{sha[:16]}.onnx"
    if out.is_file():
        return out
    try:
        from resform.deployment.export import export_onnx
    except ImportError as exc:
        raise FlightError(
            f"policy '{source}' has no policy.onnx exported from its weights, and exporting "
            f"one needs torch ({exc}); run 'resform export --policy {source} --out FILE' "
            "where torch is installed and fly with policy.source = FILE") from exc

    cache.mkdir(parents=True, exist_ok=True)
    tmp = cache / f".{out.name}.{os.getpid()}.tmp.onnx"
    export_onnx(weights.parent, tmp)
    os.replace(tmp, out)
    return out


class OnnxPolicy:
    """The exported actor under onnxruntime (single-threaded by default): ``(self_obs [B, 10]
    (or [B, 17] with leader memory, ``memory``),
    nbr_obs [B, n_max, 6], nbr_mask [B, n_max]) -> action [B, 4]`` in [-1, 1].

    A residual actor exported with a ``law`` input (``law_per_scenario``) gets its law's
    constants from ``law_tau``, the drones' velocity-loop time constant (``control.law_tau``;
    ``None``: the training default in the metadata), and the action's ``v_max``."""

    def __init__(self, path: str | Path, threads: int = 1,
                 law_tau: float | None = None) -> None:
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        self.path = Path(path)
        self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        self.metadata: dict[str, str] = dict(self.session.get_modelmeta().custom_metadata_map)
        inputs = {i.name: i for i in self.session.get_inputs()}
        missing = {"self_obs", "nbr_obs", "nbr_mask"} - set(inputs)
        if missing:
            raise FlightError(f"{path}: not a resform policy ONNX (inputs {sorted(inputs)})")
        shape_n = inputs["nbr_obs"].shape[1]
        self.n_max = int(self.metadata.get("n_max", shape_n if isinstance(shape_n, int) else 6))
        self.v_max = float(self.metadata.get("v_max", "3.0"))
        self.yaw_rate_max = float(self.metadata.get("yaw_rate_max", "1.5"))
        self.decision_period = int(self.metadata.get("decision_period", "1"))
        # leader memory: the runtime appends its columns to o1 (resform.simulation.memory)
        self.memory = self.metadata.get("memory", "0") == "1"
        # "relay": the memory takes the neighbours' relayed estimates (memory.relay)
        self.memory_source = self.metadata.get("memory_source", "own")
        # the leader acceleration's columns after the memory's (memory.acceleration)
        self.leader_acc = self.metadata.get("leader_acc", "0") == "1"
        dim = inputs["self_obs"].shape[-1]
        self.self_dim = dim if isinstance(dim, int) else (
            10 + (7 if self.memory else 0) + (3 if self.leader_acc else 0))
        self.output = self.session.get_outputs()[0].name
        self.law: np.ndarray | None = None
        if "law" in inputs:
            tau = float(self.metadata.get("law_tau", "0.1")) if law_tau is None else law_tau
            self.law = np.array([tau, self.v_max, KP, KV], dtype=np.float32)

    def __call__(self, self_obs: np.ndarray, nbr_obs: np.ndarray,
                 nbr_mask: np.ndarray) -> np.ndarray:
        feed = {"self_obs": np.ascontiguousarray(self_obs, dtype=np.float32),
                "nbr_obs": np.ascontiguousarray(nbr_obs, dtype=np.float32),
                "nbr_mask": np.ascontiguousarray(nbr_mask, dtype=bool)}
        if self.law is not None:
            feed["law"] = self.law
        return self.session.run([self.output], feed)[0]


class LawPolicy:
    """A learning-free law of :data:`resform.control.laws.LAWS` in place of a learned
    policy: :class:`~resform.control.laws.MemoryLaw`, the very code the simulator's
    controllers run, on NumPy. The runtime calls :meth:`velocity_command` every tick with
    the tick's measurements (the law dead-reckons its leader memory over ``dt``, and with
    a relay takes the neighbours' estimates); ``hold_ticks`` does not apply.

    ``tau``: the drones' velocity-loop time constant the law assumes (``control.law_tau``);
    ``ahead_steps``: the ticks ``relay-ahead`` predicts (``control.law_latency``), its
    remembered commands unlimited (the runtime's own limits rarely bind in formation);
    ``n_max``: the neighbours sensed (the simulator's default buffer); ``comm_range``: the
    sensing range d_c (``formation.comm_range``), which ``relay-keep``, ``relay-reach`` and
    ``relay-judge`` keep a neighbour inside; ``gain_tau``: the time constant the critically
    damped laws make their gains for (``control.law_gain_tau``; ``None``: ``tau``; the
    paper's gains of ``displacement``, ``pred-`` and ``relay-displacement`` ignore it).
    """

    n_max = 6
    memory = False  # the law keeps its own memory; the runtime appends no memory columns
    leader_acc = False
    self_dim = 10

    def __init__(self, name: str, tau: float, dt: float, ahead_steps: int = 0,
                 comm_range: float | None = None, gain_tau: float | None = None) -> None:
        gains = (critical_gains(gain_tau) if gain_tau is not None and LAWS[name].critical
                 else (None, None))
        self.law = MemoryLaw(name, tau, dt, kp=gains[0], kv=gains[1], ahead_steps=ahead_steps,
                             comm_range=comm_range)
        self.name = name
        self.path = Path(name)
        self.metadata: dict[str, str] = {
            "law": name, "tau": repr(self.law.tau), "kp": repr(self.law.kp),
            "kv": repr(self.law.kv), "memory_source": self.law.spec.memory or "none",
            "ahead_steps": str(self.law.ahead_steps),
            "keep_range": repr(self.law.keep_range)}

    def reset(self) -> None:
        self.law.reset()

    def velocity_command(self, meas) -> np.ndarray:  # noqa: ANN001 - Measurements on NumPy
        """``[B, F, 3]`` world velocity command (m/s, before the runtime's limits)."""
        return self.law.velocity_command(meas)


def load_flight_policy(cfg: FlightConfig) -> OnnxPolicy | LawPolicy:
    """The policy a flight config names: a law of :data:`~resform.control.laws.LAWS`
    (``control.law_tau``, ticked at ``control.control_hz``; ``relay-ahead``, ``relay-keep``,
    ``relay-reach`` and ``relay-judge`` predict ``control.law_latency`` ahead, the last three
    keep a neighbour inside ``formation.comm_range``) or an ONNX policy
    (:func:`resolve_policy_onnx`; a ``law`` input, too, takes ``control.law_tau``).
    ``sep-<name>`` loads ``name``: the push is the runtime's
    (:class:`~resform.deployment.formation.FormationController`)."""
    source, _ = separation_source(cfg.policy.source)
    if source in LAWS:
        ahead = round(cfg.control.law_latency * cfg.control.control_hz) \
            if LAWS[source].ahead else 0
        return LawPolicy(source, cfg.control.law_tau, 1.0 / cfg.control.control_hz,
                         ahead_steps=ahead, comm_range=cfg.comm_range,
                         gain_tau=cfg.control.law_gain_tau)
    return OnnxPolicy(resolve_policy_onnx(source, cfg.policy.onnx_cache),
                      law_tau=cfg.control.law_tau)
