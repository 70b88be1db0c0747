"""Resume checkpoints: safetensors (model, optimizer state, random streams) plus JSON; no pickle."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch

from pipeline.errors import FileFormatError, LumistageError
from pipeline.fileio import atomic_write_bytes, atomic_write_json
from pipeline.ldae.config import TrainConfig
from pipeline.ldae.model import LdaeNet
from pipeline.ldae.modelio import read_tensors, tensors_to_bytes
from pipeline.ldae.optim import RmsProp
from pipeline.physics.rig import Rig

CHECKPOINT_FORMAT = "lumistage-ldae-checkpoint"
CHECKPOINT_VERSION = 1


def save_checkpoint(folder: Path, net: LdaeNet, optimizer: RmsProp, rig: Rig,
                    config: TrainConfig, *, step: int, best: float, stream_state: torch.Tensor,
                    noise_state: torch.Tensor) -> None:
    tensors: dict[str, torch.Tensor] = {f"model.{k}": v for k, v in net.state_dict().items()}
    opt = optimizer.state_dict()
    for idx, st in opt["state"].items():
        for key, value in st.items():
            tensors[f"optim.{idx}.{key}"] = torch.as_tensor(value)
    tensors["rng.stream"] = stream_state
    tensors["rng.noise"] = noise_state
    blob = tensors_to_bytes(tensors)
    atomic_write_bytes(folder / "state.safetensors", blob)
    atomic_write_json(folder / "state.json", {
        "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
        "rig": {"name": rig.name, "hash": rig.hash}, "step": int(step),
        "best_val_l_auto_uint8": best if best != float("inf") else None,
        "param_groups": opt["param_groups"], "config": config.to_json(),
        "sha256": hashlib.sha256(blob).hexdigest()})


def load_checkpoint(folder: Path, net: LdaeNet, optimizer: RmsProp, rig: Rig
                    ) -> dict[str, Any]:
    """Restore net and optimizer in place; returns step, best and the random states."""
    path = folder / "state.json"
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise FileFormatError(path, f"line {exc.lineno}", exc.msg) from None
    if doc.get("format") != CHECKPOINT_FORMAT:
        raise FileFormatError(path, "format", f"expected {CHECKPOINT_FORMAT!r}")
    if doc.get("rig", {}).get("hash") != rig.hash:
        raise LumistageError(f"{path}: checkpoint was made for rig {doc.get('rig', {}).get('name')!r}, "
                             f"not {rig.name!r}")
    blob_path = folder / "state.safetensors"
    if hashlib.sha256(blob_path.read_bytes()).hexdigest() != doc.get("sha256"):
        raise FileFormatError(path, "sha256", "does not match state.safetensors (damaged checkpoint)")
    tensors = read_tensors(blob_path)
    net.load_state_dict({k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")})
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith("optim."):
            _, idx, name = key.split(".", 2)
            state.setdefault(int(idx), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": doc["param_groups"]})
    best = doc.get("best_val_l_auto_uint8")
    return {"step": int(doc["step"]), "best_val_l_auto_uint8": float("inf") if best is None else best,
            "stream_state": tensors["rng.stream"], "noise_state": tensors["rng.noise"]}
