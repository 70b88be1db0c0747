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
import itertools
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipeline.errors import FileFormatError, LumistageError
from pipeline.fileio import (
    atomic_write_bytes,
    atomic_write_json,
    load_json_object,
    non_finite_field,
    short_repr,
)
from pipeline.ldae.model import (
    LEAKY_SLOPE,
    NUM_LAYERS,
    LdaeArchitecture,
    LdaeNet,
    default_hidden_widths,
    quantize_uint8,
)
from pipeline.physics.rig import MAX_LEDS, Rig
from pipeline.resources import resource_path

MODEL_FORMAT = "lumistage-ldae-model"
MODEL_VERSION = 1
SIDECAR = "model.json"
WEIGHTS = "weights.safetensors"
KINDS = ("ldae", "pca")
MAX_WIDTH = 1 << 16  # a hidden layer wider than this is no decoder Lumistage trains
# Checked before the network is allocated: 4 GiB of float32 weights, ~7x the paper's decoder.
MAX_PARAMETERS = 1 << 30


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


def _bounded_int(value: Any, path: Path, name: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise FileFormatError(path, name, f"expected an integer in {low:,}..{high:,}, "
                              f"got {short_repr(value)}")
    return value


def decoder_parameters(num_leds: int, num_patterns: int, hidden_widths: list[int]) -> int:
    """Weights of the decoder's fully connected layers (what allocating the network costs)."""
    widths = [num_patterns, *(hidden_widths or default_hidden_widths(num_leds)), num_leds]
    return sum(a * b for a, b in itertools.pairwise(widths))


def _check_architecture(doc: dict[str, Any], path: Path) -> None:
    """``rig.num_leds`` and ``architecture``: in range and small enough to allocate."""
    num_leds = _bounded_int(_field(doc, path, "rig.num_leds", int), path, "rig.num_leds", 1, MAX_LEDS)
    arch = _field(doc, path, "architecture", dict)
    _bounded_int(arch.get("num_leds"), path, "architecture.num_leds", 1, MAX_LEDS)
    if arch["num_leds"] != num_leds:
        raise FileFormatError(path, "architecture.num_leds", f"{arch['num_leds']} != rig.num_leds "
                              f"{num_leds}")
    patterns = _bounded_int(arch.get("num_patterns"), path, "architecture.num_patterns", 1, num_leds)
    widths = arch.get("hidden_widths")
    if not isinstance(widths, list) or len(widths) not in (0, NUM_LAYERS - 1):
        raise FileFormatError(path, "architecture.hidden_widths", f"expected a list of {NUM_LAYERS - 1} "
                              "positive integers (or [] for the default)")
    for i, width in enumerate(widths):
        _bounded_int(width, path, f"architecture.hidden_widths[{i}]", 1, MAX_WIDTH)
    slope = arch.get("leaky_slope", LEAKY_SLOPE)
    if isinstance(slope, bool) or not isinstance(slope, int | float) or not 0 <= slope < 1:
        raise FileFormatError(path, "architecture.leaky_slope",
                              f"expected a number in [0, 1), got {short_repr(slope)}")
    count = decoder_parameters(num_leds, patterns, widths)
    if count > MAX_PARAMETERS:  # before LdaeNet allocates it
        raise FileFormatError(path, "architecture.hidden_widths", f"make a decoder of {count:,} weights, "
                              f"more than the {MAX_PARAMETERS:,} Lumistage loads")


def _check_summary(doc: dict[str, Any], path: Path) -> None:
    """The fields that repeat the architecture (``num_patterns``, ``widths``, ``mean_lumitexel``)."""
    arch = doc["architecture"]
    if "num_patterns" in doc and doc["num_patterns"] != arch["num_patterns"]:
        raise FileFormatError(path, "num_patterns", f"{short_repr(doc['num_patterns'])} != "
                              f"architecture.num_patterns {arch['num_patterns']}")
    widths = [*(arch["hidden_widths"] or default_hidden_widths(arch["num_leds"])), arch["num_leds"]]
    if "widths" in doc and doc["widths"] != widths:
        raise FileFormatError(path, "widths", "do not match architecture.hidden_widths and num_leds")
    mean = doc.get("mean_lumitexel", [0.0] * arch["num_leds"])
    if (not isinstance(mean, list) or len(mean) != arch["num_leds"]
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in mean)):
        raise FileFormatError(path, "mean_lumitexel", f"expected a list of {arch['num_leds']} numbers")


def read_sidecar(folder: Path) -> dict[str, Any]:
    """The validated model.json of a model folder: every field's type and range."""
    path = folder / SIDECAR
    doc = load_json_object(path, missing=f"{folder}: not a model folder (no {SIDECAR})")
    if doc.get("format") != MODEL_FORMAT:
        raise FileFormatError(path, "format", f"expected {MODEL_FORMAT!r}, "
                              f"got {short_repr(doc.get('format'))}")
    version = _bounded_int(_field(doc, path, "version", int), path, "version", 1, 1 << 31)
    if version > MODEL_VERSION:
        raise FileFormatError(path, "version", f"version {version} is newer than this Lumistage "
                              f"reads ({MODEL_VERSION}); update Lumistage")
    bad = non_finite_field(doc)
    if bad is not None:  # json reads NaN; a NaN slope or metric must not load as if it were a number
        raise FileFormatError(path, bad, "must be a finite number, not NaN or infinity")
    if doc.get("kind", "ldae") not in KINDS:
        raise FileFormatError(path, "kind", f"expected one of {', '.join(KINDS)}, "
                              f"got {short_repr(doc['kind'])}")
    _field(doc, path, "rig.name", str)
    _field(doc, path, "rig.hash", str)
    _check_architecture(doc, path)
    _check_summary(doc, path)
    _field(doc, path, "weights.sha256", str)
    if doc["weights"].get("storage", "float32") not in WEIGHT_STORAGES:
        raise FileFormatError(path, "weights.storage", f"expected one of {', '.join(WEIGHT_STORAGES)}")
    _bounded_int(_field(doc, path, "step", int), path, "step", 0, 1 << 62)
    _field(doc, path, "metrics", dict)
    if not isinstance(doc.get("training", {}), dict):
        raise FileFormatError(path, "training", "expected an object")
    return doc


def architecture_from_sidecar(doc: dict[str, Any], path: Path) -> LdaeArchitecture:
    """The architecture of a sidecar ``read_sidecar`` validated."""
    a = doc["architecture"]
    try:
        return LdaeArchitecture(num_leds=a["num_leds"], num_patterns=a["num_patterns"],
                                hidden_widths=tuple(a["hidden_widths"]),
                                leaky_slope=float(a.get("leaky_slope", LEAKY_SLOPE)))
    except (TypeError, ValueError) as exc:
        raise FileFormatError(path / SIDECAR, "architecture", str(exc)) from None


def _check_finite_weights(state: dict[str, torch.Tensor], path: Path) -> None:
    """A diverged training saves NaN weights: refuse them rather than decode NaN lumitexels."""
    for key, tensor in state.items():
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise FileFormatError(path, key, "holds NaN or infinite values")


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
    _check_finite_weights(state, folder / WEIGHTS)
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
        # in place: on kang2018 the output is 10,240 floats per row, and two more passes over
        # it cost a quarter of the decoder's own time
        return self.net.decoder(code).add_(self.net.mean).clamp_(min=0)

    def to(self, device: str | torch.device) -> LdaeModel:
        self.net.to(device)
        return self

    def trained_for_nominal_rig(self) -> bool:
        """Whether the model's rig is a built-in (nominal) rig as shipped: its name and hash match."""
        from pipeline.physics.rig import BUILTIN_RIGS, load_rig

        if self.rig_name not in BUILTIN_RIGS:
            return False
        try:
            return load_rig(self.rig_name).hash == self.rig_hash
        except LumistageError:
            return False

    def rig_mismatch(self, rig: Rig) -> str | None:
        """Why this model cannot be used with ``rig`` (None when it can). A model of the nominal rig
        and a calibrated (per-LED) rig is said as such: the calibrated rig needs its own model."""
        if rig.hash == self.rig_hash and rig.num_leds == self.num_leds:
            return None
        if rig.summary()["per_led"] and rig.num_leds == self.num_leds and self.trained_for_nominal_rig():
            file = rig.path if rig.path and not rig.path.startswith("<") else "FILE"
            return (f"{self.path}: this model was trained for the nominal rig {self.rig_name!r} (hash "
                    f"{self.rig_hash[:12]}); the rig in use, {rig.name!r} (hash {rig.hash[:12]}), is "
                    f"calibrated, and a calibrated rig needs a model trained for it: lumistage train "
                    f"--rig {file} --out RUN (or use the nominal rig with this model)")
        return (f"{self.path}: this model was made for rig {self.rig_name!r} (hash "
                f"{self.rig_hash[:12]}, {self.num_leds} LEDs), not for rig {rig.name!r} (hash "
                f"{rig.hash[:12]}, {rig.num_leds} LEDs); train or pick a model for this rig")

    def check_rig(self, rig: Rig) -> None:
        why = self.rig_mismatch(rig)
        if why is not None:
            raise LumistageError(why)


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
