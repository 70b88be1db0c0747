"""RMSProp with momentum (Tieleman and Hinton 2012), the paper's optimiser, in plain tensor ops.

The update is torch's ``RMSprop(alpha, eps, momentum)``:
``v = a v + (1 - a) g^2;  b = mu b + g / (sqrt(v) + eps);  w -= lr b``.
It is written out here because constructing any ``torch.optim`` optimiser imports
``torch._dynamo``, which costs 5-20 s per process on a loaded CPU (the studio's first
training and every test would pay it) for nothing this small loop needs. State names and
the ``state_dict`` layout follow torch's, so checkpoints store it as plain tensors.
"""

from __future__ import annotations

from typing import Any

import torch


class RmsProp:
    def __init__(self, params: list[torch.Tensor], lr: float, alpha: float = 0.9, eps: float = 1e-8,
                 momentum: float = 0.9) -> None:
        self.params = list(params)
        self.param_groups: list[dict[str, Any]] = [
            {"lr": lr, "alpha": alpha, "eps": eps, "momentum": momentum,
             "params": list(range(len(self.params)))}]
        self.state: dict[int, dict[str, torch.Tensor]] = {}

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            if set_to_none:
                p.grad = None
            elif p.grad is not None:
                p.grad.zero_()

    @torch.no_grad()
    def step(self) -> None:
        g = self.param_groups[0]
        lr, alpha, eps, mu = g["lr"], g["alpha"], g["eps"], g["momentum"]
        for i, p in enumerate(self.params):
            if p.grad is None:
                continue
            st = self.state.get(i)
            if st is None:
                st = self.state[i] = {"step": torch.zeros((), dtype=torch.float32),
                                      "square_avg": torch.zeros_like(p),
                                      "momentum_buffer": torch.zeros_like(p)}
            st["step"] += 1
            v = st["square_avg"].mul_(alpha).addcmul_(p.grad, p.grad, value=1 - alpha)
            buf = st["momentum_buffer"].mul_(mu).addcdiv_(p.grad, v.sqrt().add_(eps))
            p.add_(buf, alpha=-lr)

    def state_dict(self) -> dict[str, Any]:
        return {"state": self.state, "param_groups": [dict(g) for g in self.param_groups]}

    def load_state_dict(self, doc: dict[str, Any]) -> None:
        groups = doc["param_groups"]
        if len(groups) != 1 or len(groups[0]["params"]) != len(self.params):
            raise ValueError("optimizer state does not match the parameters")
        for key in ("lr", "alpha", "eps", "momentum"):
            self.param_groups[0][key] = float(groups[0][key])
        self.state = {}
        for i, st in doc["state"].items():
            p = self.params[int(i)]
            self.state[int(i)] = {"step": st["step"].float().reshape(()),
                                  "square_avg": st["square_avg"].to(p), "momentum_buffer":
                                  st["momentum_buffer"].to(p)}
