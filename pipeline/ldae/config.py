"""Training configuration (every knob of Sec. 7, with the paper's values as defaults)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from pipeline.errors import FileFormatError

CONFIG_FORMAT = "lumistage-ldae-train-config"
CONFIG_VERSION = 1
VALIDATION_SEED = 1_000_003  # the held-out validation set; never used for training


@dataclass
class TrainConfig:
    rig: str = "mini"
    num_patterns: int = 16
    steps: int = 300_000  # the paper: 250K at lr, then 50K at lr_final
    lr: float = 1e-4
    lr_final: float = 1e-6
    lr_drop_fraction: float = 5 / 6  # the step of the drop, as a fraction of ``steps``
    batch_size: int = 50
    momentum: float = 0.9
    rms_decay: float = 0.9  # TensorFlow's RMSProp default (the paper's framework)
    rms_eps: float = 1e-8
    barrier_lambda: float = 0.03
    barrier_epsilon: float = 0.005
    hidden_widths: list[int] = field(default_factory=list)  # empty: the rig's default
    seed: int = 0
    validation_size: int = 10_000
    validation_seed: int = VALIDATION_SEED
    mean_samples: int = 20_000
    bn_samples: int = 10_000  # lumitexels for the exact BN statistics before each validation
    distribution: str = "anisotropic"
    encoder: str = "learned"  # "learned" or "pca" (fixed PCA patterns, Sec. 8.2)
    pca_samples: int = 50_000
    # Beyond the paper (on by default: measured better, docs/ldae.md): train through the
    # 8-bit patterns (straight-through) and with relative Gaussian noise κ on measurements.
    quantize_in_loop: bool = True
    noise_in_loop: float = 0.01
    report_every: int = 100
    validate_every: int = 2_000
    checkpoint_every: int = 2_000
    device: str = "auto"
    # how saved models store the decoder's weights ("float16" halves the file; docs/ldae.md)
    weights_storage: str = "float32"
    # bfloat16 autocast of the forward pass on CUDA (ignored on the CPU)
    mixed_precision: bool = True

    @property
    def lr_drop_step(self) -> int:
        return round(self.steps * self.lr_drop_fraction)

    def learning_rate(self, step: int) -> float:
        return self.lr if step < self.lr_drop_step else self.lr_final

    def to_json(self) -> dict[str, Any]:
        return {"format": CONFIG_FORMAT, "version": CONFIG_VERSION, **asdict(self)}

    @classmethod
    def from_json(cls, doc: dict[str, Any], path: str | Path = "config") -> TrainConfig:
        if doc.get("format") != CONFIG_FORMAT:
            raise FileFormatError(path, "format", f"expected {CONFIG_FORMAT!r}")
        if int(doc.get("version", 0)) > CONFIG_VERSION:
            raise FileFormatError(path, "version", "newer than this Lumistage reads")
        known = {f.name: f for f in fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in doc.items():
            if key in ("format", "version"):
                continue
            if key not in known:
                raise FileFormatError(path, key, "unknown setting")
            default = getattr(cls(), key)
            if isinstance(default, bool) != isinstance(value, bool) or (
                    isinstance(default, (int, float)) and not isinstance(value, (int, float))):
                raise FileFormatError(path, key, f"expected {type(default).__name__}")
            kwargs[key] = value
        cfg = cls(**kwargs)
        cfg.validate(path)
        return cfg

    def validate(self, path: str | Path = "config") -> None:
        checks = [
            ("num_patterns", self.num_patterns >= 1, "must be at least 1"),
            ("steps", self.steps >= 1, "must be at least 1"),
            ("batch_size", self.batch_size >= 2, "must be at least 2 (batch normalization)"),
            ("lr", self.lr > 0, "must be positive"),
            ("lr_final", self.lr_final > 0, "must be positive"),
            ("validation_size", self.validation_size >= 1, "must be at least 1"),
            ("encoder", self.encoder in ("learned", "pca"), "must be 'learned' or 'pca'"),
            ("noise_in_loop", self.noise_in_loop >= 0, "must be >= 0"),
            ("hidden_widths", len(self.hidden_widths) in (0, 10), "give 10 hidden widths or none"),
            ("weights_storage", self.weights_storage in ("float32", "float16"),
             "must be 'float32' or 'float16'"),
        ]
        for name, ok, problem in checks:
            if not ok:
                raise FileFormatError(path, name, problem)
