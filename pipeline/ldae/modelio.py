"""Model files (interface A): safetensors weights plus a JSON sidecar; nothing is unpickled.

A model is a folder::

    model.json            format "lumistage-ldae-model", version 1 (see docs/ldae.md)
    weights.safetensors   encoder patterns, decoder, batch-norm statistics, mean lumitexel

The sidecar names the rig (name and hash), the architecture, the mean lumitexel, the
training configuration, the step, the validation L_auto and the SHA-256 of the weights
file, which loading checks. Writes are atomic (temp file, then rename; weights first,
sidecar last), so a reader sees the old model or the new one.
"""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipeline.errors import FileFormatError, LumistageError
from pipeline.fileio import atomic_write_bytes, atomic_write_json, load_json_object
from pipeline.ldae.model import LdaeArchitecture, LdaeNet, quantize_uint8
from pipeline.physics.rig import Rig
from pipeline.resources import resource_path

MODEL_FORMAT = "lumistage-ldae-model"
MODEL_VERSION = 1
SIDECAR = "model.json"
WEIGHTS = "weights.safetensors"


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def tensors_to_bytes(tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> bytes:
    from safetensors.torch import save

    return save({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, metadata=metadata)


def read_tensors(path: Path) -> dict[str, torch.Tensor]:
    """All tensors of a safetensors file (never a pickle); errors name the file."""
    from safetensors import SafetensorError
    from safetensors.torch import load

    try:
        return load(path.read_bytes())
    except FileNotFoundError:
        raise LumistageError(f"{path}: file not found") from None
    except (SafetensorError, ValueError, OSError) as exc:
        raise FileFormatError(path, "", f"not a readable safetensors file ({exc})") from None


# ----------------------------------------------------------------------------- writing


WEIGHT_STORAGES = ("float32", "float16")


def stored_state(net: LdaeNet, storage: str = "float32") -> dict[str, torch.Tensor]:
    """The state dict as written: with ``float16``, the decoder's FC weight matrices in half
    precision (they are nearly all of the bytes); patterns, mean, biases and batch-norm
    statistics stay float32, so the 8-bit patterns are exactly those trained."""
    if storage not in WEIGHT_STORAGES:
        raise LumistageError(f"weights storage must be one of {', '.join(WEIGHT_STORAGES)}, got {storage!r}")
    state = dict(net.state_dict())
    if storage == "float16":
        for key, value in state.items():
            if key.startswith("decoder.") and key.endswith(".weight") and value.ndim == 2:
                state[key] = value.half()
    return state


def save_model(folder: str | Path, net: LdaeNet, rig: Rig, *, training: dict[str, Any],
               step: int, metrics: dict[str, Any], kind: str = "ldae", storage: str = "float32") -> Path:
    """Write ``net`` as a model folder for ``rig`` (atomic per file; sidecar last).

    ``storage`` ``float16`` halves the file (decoder weights in half precision); loading
    always computes in float32.
    """
    folder = Path(folder)
    state = stored_state(net, storage)
    blob = tensors_to_bytes(state, {"format": MODEL_FORMAT, "version": str(MODEL_VERSION)})
    atomic_write_bytes(folder / WEIGHTS, blob)
    doc = {
        "format": MODEL_FORMAT,
        "version": MODEL_VERSION,
        "kind": kind,
        "rig": {"name": rig.name, "hash": rig.hash, "num_leds": rig.num_leds},
        "architecture": net.arch.to_json(),
        "num_patterns": net.arch.num_patterns,
        "widths": list(net.arch.widths),
        "mean_lumitexel": [float(v) for v in net.mean.detach().cpu().tolist()],
        "training": training,
        "step": int(step),
        "metrics": metrics,
        "weights": {"file": WEIGHTS, "sha256": hashlib.sha256(blob).hexdigest(), "storage": storage},
        "written_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    atomic_write_json(folder / SIDECAR, doc)
    return folder


# ----------------------------------------------------------------------------- reading


def resolve_model_path(name_or_path: str | Path) -> Path:
    """A model folder: a path (folder or its model.json) or a name in resources/models/."""
    text = str(name_or_path)
    path = Path(text)
    if path.is_file() and path.name == SIDECAR:
        return path.parent
    if path.is_dir():
        return path
    if os.sep not in text and "/" not in text:
        shipped = resource_path("models", text)
        if shipped.is_dir():
            return shipped
        known = sorted(p.name for p in resource_path("models").glob("*") if (p / SIDECAR).exists())
        raise LumistageError(f"no model named {text!r} (shipped models: {', '.join(known) or 'none'}; "
                             "or give a model folder)")
    raise LumistageError(f"{path}: model folder not found")


def _field(doc: dict[str, Any], path: Path, name: str, kind: type | tuple[type, ...]) -> Any:
    cur: Any = doc
    for part in name.split("."):
        if not isinstance(cur, dict) or part not in cur:
            raise FileFormatError(path, name, "missing")
        cur = cur[part]
    if not isinstance(cur, kind) or (isinstance(cur, bool) and kind is not bool):
        raise FileFormatError(path, name, f"expected {getattr(kind, '__name__', kind)}, "
                              f"got {type(cur).__name__}")
    return cur


def read_sidecar(folder: Path) -> dict[str, Any]:
    """The validated model.json of a model folder."""
    path = folder / SIDECAR
    doc = load_json_object(path, missing=f"{folder}: not a model folder (no {SIDECAR})")
    if doc.get("format") != MODEL_FORMAT:
        raise FileFormatError(path, "format", f"expected {MODEL_FORMAT!r}, got {doc.get('format')!r}")
    version = _field(doc, path, "version", int)
    if version > MODEL_VERSION:
        raise FileFormatError(path, "version", f"version {version} is newer than this Lumistage "
                              f"reads ({MODEL_VERSION}); update Lumistage")
    _field(doc, path, "rig.name", str)
    _field(doc, path, "rig.hash", str)
    num_leds = _field(doc, path, "rig.num_leds", int)
    arch = _field(doc, path, "architecture", dict)
    for key in ("num_leds", "num_patterns"):
        if not isinstance(arch.get(key), int) or arch[key] <= 0:
            raise FileFormatError(path, f"architecture.{key}", "expected a positive integer")
    if arch["num_leds"] != num_leds:
        raise FileFormatError(path, "architecture.num_leds", f"{arch['num_leds']} != rig.num_leds "
                              f"{num_leds}")
    widths = arch.get("hidden_widths")
    if not isinstance(widths, list) or not all(isinstance(w, int) and w > 0 for w in widths):
        raise FileFormatError(path, "architecture.hidden_widths", "expected a list of positive integers")
    _field(doc, path, "weights.sha256", str)
    _field(doc, path, "step", int)
    _field(doc, path, "metrics", dict)
    return doc


def architecture_from_sidecar(doc: dict[str, Any], path: Path) -> LdaeArchitecture:
    a = doc["architecture"]
    try:
        return LdaeArchitecture(num_leds=a["num_leds"], num_patterns=a["num_patterns"],
                                hidden_widths=tuple(a["hidden_widths"]),
                                leaky_slope=float(a.get("leaky_slope", 0.2)))
    except ValueError as exc:
        raise FileFormatError(path / SIDECAR, "architecture", str(exc)) from None


def _load_weights_checked(folder: Path, doc: dict[str, Any]
                          ) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """Weights whose SHA-256 matches the sidecar; one retry covers a concurrent rewrite."""
    for attempt in range(2):
        blob_path = folder / WEIGHTS
        try:
            blob = blob_path.read_bytes()
        except FileNotFoundError:
            raise LumistageError(f"{blob_path}: weights file not found") from None
        digest = hashlib.sha256(blob).hexdigest()
        if digest == doc["weights"]["sha256"]:
            from safetensors import SafetensorError
            from safetensors.torch import load

            try:
                return doc, load(blob)
            except (SafetensorError, ValueError) as exc:
                raise FileFormatError(blob_path, "", f"not a readable safetensors file ({exc})") from None
        if attempt == 0:
            time.sleep(0.2)
            doc = read_sidecar(folder)
    raise FileFormatError(folder / SIDECAR, "weights.sha256",
                          f"does not match {WEIGHTS} (the file is damaged or from another model)")


def load_net(folder: Path) -> tuple[LdaeNet, dict[str, Any]]:
    """The network and sidecar of a model folder, on the CPU, in eval mode."""
    doc = read_sidecar(folder)
    doc, state = _load_weights_checked(folder, doc)
    arch = architecture_from_sidecar(doc, folder)
    net = LdaeNet(arch)
    # float16 storage (decoder weights): computed in float32 like any other model
    state = {k: v.float() if v.dtype == torch.float16 else v for k, v in state.items()}
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0] if str(exc) else "mismatch"
        raise FileFormatError(folder / WEIGHTS, "", f"weights do not fit the architecture in "
                              f"{SIDECAR} ({first})") from None
    net.eval()
    return net, doc


@dataclass
class LdaeModel:
    """A trained model ready for acquisition: uint8 patterns and a decoder (interface A)."""

    net: LdaeNet
    sidecar: dict[str, Any]
    path: Path
    sha256: str

    @property
    def rig_name(self) -> str:
        return str(self.sidecar["rig"]["name"])

    @property
    def rig_hash(self) -> str:
        return str(self.sidecar["rig"]["hash"])

    @property
    def num_patterns(self) -> int:
        return self.net.arch.num_patterns

    @property
    def num_leds(self) -> int:
        return self.net.arch.num_leds

    @property
    def kind(self) -> str:
        return str(self.sidecar.get("kind", "ldae"))

    @property
    def device(self) -> torch.device:
        return self.net.mean.device

    def patterns_float(self) -> np.ndarray:
        """The trained encoder weights (#, c) float32, not clamped."""
        return self.net.patterns.detach().cpu().numpy().copy()

    def patterns_uint8(self) -> np.ndarray:
        """What the LED controller shows (PWM / 255): (#, c) uint8."""
        return quantize_uint8(self.net.patterns).cpu().numpy()

    def patterns_quantized(self) -> torch.Tensor:
        """The uint8 patterns as float in [0, 1] on the model's device, (#, c)."""
        return torch.as_tensor(self.patterns_uint8(), device=self.device).float() / 255.0

    def encoded_mean(self) -> np.ndarray:
        """B(mean lumitexel) under the uint8 patterns, (#,): what decode subtracts."""
        return (self.patterns_quantized() @ self.net.mean).cpu().numpy()

    def mean_lumitexel(self) -> np.ndarray:
        return self.net.mean.detach().cpu().numpy().copy()

    def measure(self, lumitexels: torch.Tensor) -> torch.Tensor:
        """Eq. 3 with the uint8 patterns: (N, c) -> (N, #)."""
        p = self.patterns_quantized()
        return lumitexels.to(device=self.device, dtype=p.dtype) @ p.t()

    @torch.no_grad()
    def decode(self, measurements: torch.Tensor, quantized: bool = True) -> torch.Tensor:
        """Raw photograph values under the uint8 patterns (N, #) -> lumitexels (N, c) >= 0.

        The encoded mean is subtracted and the mean lumitexel added back inside.
        ``quantized=False`` decodes measurements taken with the float patterns instead.
        """
        b = torch.as_tensor(measurements).to(device=self.device, dtype=torch.float32)
        if b.ndim != 2 or b.shape[1] != self.num_patterns:
            raise LumistageError(f"decode expects measurements of shape (N, {self.num_patterns}), "
                                 f"got {tuple(b.shape)}")
        self.net.eval()
        p = self.patterns_quantized() if quantized else self.net.patterns
        code = b - p @ self.net.mean
        return (self.net.decoder(code) + self.net.mean).clamp(min=0)

    def to(self, device: str | torch.device) -> LdaeModel:
        self.net.to(device)
        return self

    def check_rig(self, rig: Rig) -> None:
        if rig.hash != self.rig_hash or rig.num_leds != self.num_leds:
            raise LumistageError(
                f"{self.path}: this model was made for rig {self.rig_name!r} (hash "
                f"{self.rig_hash[:12]}, {self.num_leds} LEDs), not for rig {rig.name!r} (hash "
                f"{rig.hash[:12]}, {rig.num_leds} LEDs); train or pick a model for this rig")


def load_model(name_or_path: str | Path, rig: Rig | None = None) -> LdaeModel:
    """Load a model folder or a shipped model by name; with ``rig``, refuse another rig's model."""
    folder = resolve_model_path(name_or_path)
    net, doc = load_net(folder)
    model = LdaeModel(net=net, sidecar=doc, path=folder, sha256=doc["weights"]["sha256"])
    if rig is not None:
        model.check_rig(rig)
    return model


def rig_of_model(model: LdaeModel, rig: str | None = None) -> Rig:
    """The rig a model was made for: ``rig`` if given (checked), else by the model's rig name."""
    from pipeline.physics.rig import load_rig

    name = rig if rig else str(model.sidecar.get("training", {}).get("rig") or model.rig_name)
    try:
        loaded = load_rig(name)
    except LumistageError:
        if rig:
            raise
        loaded = load_rig(model.rig_name)
    model.check_rig(loaded)
    return loaded
