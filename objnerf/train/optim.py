"""Adam (Kingma and Ba, 2015) as ``torch.optim.Adam`` computes it, without ``torch.optim``.

Why not ``torch.optim.Adam`` itself: its constructor imports ``torch._dynamo``, about a second
of every run's start (docs/performance.md, "Per-run overhead in short runs"), which a study of
hundreds of short runs pays hundreds of times. The arithmetic here is PyTorch's own, op for op,
so trained fields are bitwise the same (``tests/test_equations.py`` steps both side by side), and
the state dict has ``torch.optim.Adam``'s layout, so checkpoints load into either.

For a parameter ``p`` with gradient ``g`` at step ``t`` (1, 2, ...):

    m = beta1 m + (1 - beta1) g           v = beta2 v + (1 - beta2) g^2
    p = p - lr / (1 - beta1^t) * m / (sqrt(v) / sqrt(1 - beta2^t) + eps)

Worked example: one step from ``m = v = 0`` with ``g = 2``, ``lr = 0.1`` and a tiny ``eps`` moves
``p`` by ``-0.1 * 2 / sqrt(4) = -0.1``: Adam's first step is ``lr`` times the gradient's sign.

``fused=True`` runs PyTorch's fused kernel (``torch._fused_adam_``: one pass over each tensor,
6 times faster than the step below on the hash tables); ``fused=False`` runs the single-tensor
step of ``torch.optim.Adam`` on the CPU (``foreach`` off), as the pose corrections always have.
Parameters without a gradient in a step are skipped, and their state is made the first time they
have one, as in ``torch.optim``.
"""

from __future__ import annotations

import torch


class Adam:
    def __init__(self, params, lr: float, betas: tuple[float, float], eps: float, fused: bool):
        self.params = list(params)
        if not self.params:
            raise ValueError("Adam: no parameters to optimise")
        self.lr, self.betas, self.eps, self.fused = float(lr), (float(betas[0]), float(betas[1])), float(eps), fused
        self.state: dict[int, dict[str, torch.Tensor]] = {}  # parameter index -> step, exp_avg, exp_avg_sq

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    def _state(self, index: int) -> dict[str, torch.Tensor]:
        if index not in self.state:
            p = self.params[index]
            # torch.optim keeps the fused kernel's step on the parameter's device, the other on the CPU
            step = torch.zeros((), dtype=torch.float32, device=p.device if self.fused else "cpu")
            self.state[index] = {"step": step, "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                                 "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format)}
        return self.state[index]

    @torch.no_grad()
    def step(self) -> None:
        indices = [i for i, p in enumerate(self.params) if p.grad is not None]
        if not indices:
            return
        states = [self._state(i) for i in indices]
        if self.fused:
            self._fused_step([self.params[i] for i in indices], states)
        else:
            for i, state in zip(indices, states):
                self._single_step(self.params[i], state)

    def _fused_step(self, params: list[torch.Tensor], states: list[dict[str, torch.Tensor]]) -> None:
        steps = [s["step"] for s in states]
        torch._foreach_add_(steps, 1)
        beta1, beta2 = self.betas
        torch._fused_adam_(params, [p.grad for p in params], [s["exp_avg"] for s in states],
                           [s["exp_avg_sq"] for s in states], [], steps, amsgrad=False, lr=self.lr,
                           beta1=beta1, beta2=beta2, weight_decay=0.0, eps=self.eps, maximize=False,
                           grad_scale=None, found_inf=None)

    def _single_step(self, param: torch.Tensor, state: dict[str, torch.Tensor]) -> None:
        beta1, beta2 = self.betas
        grad, exp_avg, exp_avg_sq = param.grad, state["exp_avg"], state["exp_avg_sq"]
        state["step"] += 1
        exp_avg.lerp_(grad, 1 - beta1)
        exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        step = state["step"].item()
        step_size = self.lr / (1 - beta1**step)
        denom = (exp_avg_sq.sqrt() / (1 - beta2**step) ** 0.5).add_(self.eps)
        param.addcdiv_(exp_avg, denom, value=-step_size)

    # -- checkpoints: torch.optim.Adam's layout ----------------------------------------
    def state_dict(self) -> dict:
        group = {"lr": self.lr, "betas": self.betas, "eps": self.eps, "weight_decay": 0.0, "amsgrad": False,
                 "maximize": False, "foreach": None, "capturable": False, "differentiable": False,
                 "fused": self.fused, "decoupled_weight_decay": False, "params": list(range(len(self.params)))}
        return {"state": {i: dict(s) for i, s in sorted(self.state.items())}, "param_groups": [group]}

    def load_state_dict(self, saved: dict) -> None:
        groups = saved.get("param_groups", [])
        if len(groups) != 1 or len(groups[0].get("params", [])) != len(self.params):
            raise ValueError(f"Adam: the saved state is for {sum(len(g.get('params', [])) for g in groups)} parameters "
                             f"in {len(groups)} groups, this optimiser has {len(self.params)} in one")
        state = {}
        for index, entry in saved["state"].items():
            p = self.params[int(index)]
            if entry["exp_avg"].shape != p.shape:
                raise ValueError(f"Adam: saved moments of shape {tuple(entry['exp_avg'].shape)} for a parameter "
                                 f"of shape {tuple(p.shape)}")
            state[int(index)] = {
                "step": entry["step"].to(dtype=torch.float32, device=p.device if self.fused else "cpu").clone(),
                "exp_avg": entry["exp_avg"].to(p).clone(), "exp_avg_sq": entry["exp_avg_sq"].to(p).clone()}
        self.state = state
        self.lr = float(groups[0]["lr"])


class LazyAdam:
    """tiny-cuda-nn's Adam for the hash tables (Instant-NGP's optimiser): a table value takes an
    Adam step only in the steps where its gradient is not zero, with its own step count ``t`` for
    the bias corrections; values no sample touched keep their parameter and moments. Dense Adam
    instead decays every moment and moves every value each step, touched or not.

    For a value with gradient ``g != 0`` (``t`` is its own count, 1 the first time it is touched):

        m = beta1 m + (1 - beta1) g           v = beta2 v + ((1 - beta2) g) g
        p = p - (lr / (1 - beta1^t)) m / (sqrt(v) / sqrt(1 - beta2^t) + eps)

    Worked example: a value touched in steps 1 and 5 only has ``t = 2`` after step 5, and its
    ``m`` and ``v`` are untouched by steps 2 to 4 (dense Adam would have shrunk them by
    ``beta1^3`` and ``beta2^3`` and moved ``p`` three more times).

    Two implementations of the same arithmetic, in the same order of float operations:
    :meth:`reference_step` in plain PyTorch over a dense ``param.grad`` (any device), and, when a
    :class:`~objnerf.train.fused.KeptTableGradient` is given and a fused backward has filled it,
    the C++ step over the cache lines that backward touched (``csrc/hashgrid.cpp``). The state
    (``exp_avg``, ``exp_avg_sq``, int32 ``step`` per value) is shared, so the bench can alternate
    the two on one trainer.
    """

    def __init__(self, param: torch.Tensor, lr: float, betas: tuple[float, float], eps: float, kept_gradient=None):
        self.param, self.kept_gradient = param, kept_gradient
        self.lr, self.betas, self.eps = float(lr), (float(betas[0]), float(betas[1])), float(eps)
        self.steps_taken = 0  # calls of step() that had a gradient; no value's t exceeds it
        self.state = {"step": torch.zeros_like(param, dtype=torch.int32), "exp_avg": torch.zeros_like(param),
                      "exp_avg_sq": torch.zeros_like(param)}

    def zero_grad(self) -> None:
        self.param.grad = None  # the kept gradient is cleared by the step itself

    def bias_tables(self, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``lr / (1 - beta1^t)`` and ``sqrt(1 - beta2^t)`` for ``t = 0 .. steps`` (float64 math,
        float32 values; entry 0 is never used)."""
        t = torch.arange(steps + 1, dtype=torch.float64).clamp(min=1)
        beta1, beta2 = self.betas
        return (self.lr / (1 - beta1**t)).float(), torch.sqrt(1 - beta2**t).float()

    @torch.no_grad()
    def step(self) -> None:
        kept = self.kept_gradient
        fused_pending = kept is not None and kept.pending
        if fused_pending and self.param.grad is not None:
            raise RuntimeError("LazyAdam: the tables have both a kept (fused) gradient and a dense .grad in one step")
        if not fused_pending and self.param.grad is None:
            return
        self.steps_taken += 1
        step_size, bias2_sqrt = self.bias_tables(self.steps_taken)
        if fused_pending:
            from objnerf.train import fused

            s = self.state
            fused.extension().lazy_adam_step(self.param.data, kept.grad, kept.line_marks, s["exp_avg"], s["exp_avg_sq"],
                                             s["step"], step_size, bias2_sqrt, self.betas[0], self.betas[1], self.eps)
            kept.pending = False
        else:
            self.reference_step(self.param.grad, step_size.to(self.param.device), bias2_sqrt.to(self.param.device))

    def reference_step(self, grad: torch.Tensor, step_size: torch.Tensor, bias2_sqrt: torch.Tensor) -> None:
        """The plain PyTorch step (the C++ step's twin): every value with ``grad != 0``."""
        beta1, beta2 = self.betas
        s, p = self.state, self.param.data
        touched = grad != 0
        t = torch.where(touched, s["step"] + 1, s["step"])
        m = torch.where(touched, s["exp_avg"] * beta1 + grad * (1 - beta1), s["exp_avg"])
        v = torch.where(touched, s["exp_avg_sq"] * beta2 + (grad * (1 - beta2)) * grad, s["exp_avg_sq"])
        t_long = t.long()
        denom = torch.sqrt(v) / bias2_sqrt[t_long] + self.eps
        p.copy_(torch.where(touched, p - (step_size[t_long] * m) / denom, p))
        s["step"], s["exp_avg"], s["exp_avg_sq"] = t, m, v

    # -- checkpoints ------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"lr": self.lr, "betas": self.betas, "eps": self.eps, "steps_taken": self.steps_taken,
                "state": {k: v.clone() for k, v in self.state.items()}}

    def load_state_dict(self, saved: dict) -> None:
        for key in ("step", "exp_avg", "exp_avg_sq"):
            if saved["state"][key].shape != self.param.shape:
                raise ValueError(f"LazyAdam: saved {key} of shape {tuple(saved['state'][key].shape)} for tables of shape "
                                 f"{tuple(self.param.shape)}")
        self.state = {"step": saved["state"]["step"].to(device=self.param.device, dtype=torch.int32).clone(),
                      "exp_avg": saved["state"]["exp_avg"].to(self.param).clone(),
                      "exp_avg_sq": saved["state"]["exp_avg_sq"].to(self.param).clone()}
        self.lr, self.steps_taken = float(saved["lr"]), int(saved["steps_taken"])
