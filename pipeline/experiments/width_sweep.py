"""Decoder-width sweep: held-out L_auto against training wall-clock, at equal budgets.

Each width preset trains from the same seed for the same wall-clock budget (the
paper's recipe at a constant learning rate: a short budget never reaches the drop).
At a few fractions of the budget the clock stops, the batch-norm statistics are made
exact and the held-out L_auto with the 8-bit patterns is measured, so one run gives
each preset's curve of quality against time. Evaluation time is not charged to the
budget.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from pipeline.fileio import atomic_write_json
from pipeline.ldae.config import TrainConfig
from pipeline.ldae.loss import total_loss
from pipeline.ldae.model import WIDTH_PRESETS, parameter_count
from pipeline.ldae.train import build_net, make_optimizer, recalibrate_batch_norm, validation_l_auto
from pipeline.physics.rig import Rig, load_rig
from pipeline.physics.synthesis import LumitexelStream, fixed_set

SWEEP_FORMAT = "lumistage-width-sweep"
HELD_OUT_SEED = 2_000_003  # the evaluation stream of `lumistage eval` (never trained on)


def sweep_preset(rig: Rig, preset: str, num_patterns: int, budget_s: float, held_out: torch.Tensor,
                 checkpoints: Sequence[float] = (0.25, 0.5, 0.75, 1.0), seed: int = 0,
                 bn_samples: int = 5_000, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Train one preset for ``budget_s`` seconds of training time; L_auto at each checkpoint."""
    config = TrainConfig(rig=rig.name, num_patterns=num_patterns, steps=10**9, seed=seed,
                         hidden_widths=list(WIDTH_PRESETS[preset]), bn_samples=bn_samples,
                         mean_samples=10_000, device="cpu")
    net = build_net(rig, config, torch.device("cpu"))
    optimizer = make_optimizer(net, config)
    stream = LumitexelStream(rig, config.batch_size, seed=config.seed, distribution=config.distribution)
    noise_gen = torch.Generator().manual_seed(config.seed + 3)
    curve: list[dict[str, Any]] = []
    step, trained_s = 0, 0.0
    for fraction in checkpoints:
        target = fraction * budget_s
        net.train()
        while trained_s < target:
            t0 = time.perf_counter()
            _, x = stream.next_batch()
            decoded = net(x, quantize=config.quantize_in_loop, kappa=config.noise_in_loop,
                          generator=noise_gen)
            loss, _ = total_loss(decoded, x, net.patterns, config.barrier_lambda, config.barrier_epsilon)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            step += 1
            trained_s += time.perf_counter() - t0
        recalibrate_batch_norm(net, rig, config, seed=config.seed + 10_000 + step)
        l_auto = validation_l_auto(net, held_out, quantize=True)
        curve.append({"train_s": round(trained_s, 1), "step": step, "held_out_l_auto_uint8": l_auto})
        log(f"{preset:<8} {trained_s:7.0f} s  step {step:6d}  held-out L_auto (8-bit) {l_auto:.4f}")
    weights = parameter_count(net.decoder)
    return {"preset": preset, "hidden_widths": list(WIDTH_PRESETS[preset]),
            "decoder_weights": weights, "fp16_mb": round(2 * weights / 1e6, 1),
            "steps_per_s": step / max(trained_s, 1e-9), "curve": curve,
            "final_l_auto_uint8": curve[-1]["held_out_l_auto_uint8"]}


def run_sweep(rig_name: str, presets: Sequence[str], budget_s: float, out: Path | None = None,
              num_patterns: int = 32, held_out_size: int = 2_000, threads: int = 1,
              log: Callable[[str], None] = print) -> dict[str, Any]:
    """The sweep over ``presets``; writes ``out`` (JSON) after every preset."""
    torch.set_num_threads(threads)
    rig = load_rig(rig_name)
    held_out = fixed_set(rig, held_out_size, seed=HELD_OUT_SEED)
    doc: dict[str, Any] = {"format": SWEEP_FORMAT, "version": 1, "rig": rig.name,
                           "num_leds": rig.num_leds, "num_patterns": num_patterns, "budget_s": budget_s,
                           "threads": threads, "held_out_size": held_out_size,
                           "held_out_seed": HELD_OUT_SEED, "rows": []}
    for preset in presets:
        doc["rows"].append(sweep_preset(rig, preset, num_patterns, budget_s, held_out, log=log))
        if out is not None:
            atomic_write_json(out, doc)
    return doc


if __name__ == "__main__":  # a background run: python -m pipeline.experiments.width_sweep OUT PRESETS BUDGET
    import sys

    result = run_sweep("kang2018", sys.argv[2].split(","), float(sys.argv[3]), Path(sys.argv[1]))
    print(json.dumps(result["rows"], indent=1))
