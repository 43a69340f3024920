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

``live_blocks`` (fused only) names, for a parameter, the blocks of it that can ever have a
gradient (index tuples, each selecting a contiguous block): the fused step then visits only
those. The values outside never change anyway: with ``g = m = v = 0`` the step is
``p - lr * 0 / (0 + eps) = p``. The hash encoding's dense coarse levels use 0.33 M of their
2.6 M table entries, so the bench's tables step over 6.1 M entries, not 8.4 M (bitwise the same
result, ``tests/test_equations.py``).

:meth:`Adam.hand_over` lets the backward that computes a parameter's gradient take its step
instead (the fused hash encoding's, ``encoding.HashGridFused.take_step_in_backward``: each level's
table stepped while its gradient is in cache, so the tables' 67 MB gradient is never written to
memory and read back). That backward leaves no gradient, so :meth:`Adam.step` passes the
parameter by; the arithmetic is this fused step's (``csrc/adam.h``).
"""

from __future__ import annotations

import torch


class Adam:
    def __init__(self, params, lr: float, betas: tuple[float, float], eps: float, fused: bool,
                 live_blocks: dict[torch.Tensor, list[tuple]] | None = None):
        self.params = list(params)
        if not self.params:
            raise ValueError("Adam: no parameters to optimise")
        self.live_blocks: dict[int, list[tuple]] = {}  # parameter index -> its blocks
        for param, blocks in (live_blocks or {}).items():
            if not fused:
                raise ValueError("Adam: live_blocks needs the fused step")
            index = self._index_of(param, "live_blocks")
            if not all(param[block].is_contiguous() for block in blocks):
                raise ValueError("Adam: each live block must be a contiguous part of its parameter")
            self.live_blocks[index] = list(blocks)
        self.lr, self.betas, self.eps, self.fused = float(lr), (float(betas[0]), float(betas[1])), float(eps), fused
        self.state: dict[int, dict[str, torch.Tensor]] = {}  # parameter index -> step, exp_avg, exp_avg_sq
        self.handed_over: list[BackwardStep] = []

    def zero_grad(self) -> None:
        """Gradients to None, and a new step for the steps handed over to a backward."""
        for p in self.params:
            p.grad = None
        for step in self.handed_over:
            step.taken = False

    def hand_over(self, param: torch.Tensor) -> BackwardStep:
        """Let the backward that computes ``param``'s gradient take its step (module docstring);
        where a backward makes a gradient for it after all (the plain path), :meth:`step` steps
        it as before."""
        index = self._index_of(param, "hand_over")
        if not self.fused:
            raise ValueError("Adam: hand_over needs the fused step")
        step = BackwardStep(self, index)
        self.handed_over.append(step)
        return step

    def _index_of(self, param: torch.Tensor, option: str) -> int:
        index = next((i for i, p in enumerate(self.params) if p is param), None)
        if index is None:
            raise ValueError(f"Adam: {option} names a tensor that is not one of the parameters")
        return index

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
            self._fused_step(indices, states)
        else:
            for i, state in zip(indices, states):
                self._single_step(self.params[i], state)

    def _fused_step(self, indices: list[int], states: list[dict[str, torch.Tensor]]) -> None:
        torch._foreach_add_([s["step"] for s in states], 1)
        # the kernel only reads the step counts, so a parameter's blocks can share its count
        params, grads, exp_avgs, exp_avg_sqs, steps = [], [], [], [], []
        for index, state in zip(indices, states):
            p = self.params[index]
            for block in self.live_blocks.get(index, [(...,)]):
                params.append(p[block])
                grads.append(p.grad[block])
                exp_avgs.append(state["exp_avg"][block])
                exp_avg_sqs.append(state["exp_avg_sq"][block])
                steps.append(state["step"])
        fused_adam(params, grads, exp_avgs, exp_avg_sqs, steps, self.lr, self.betas, self.eps)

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


def fused_adam(params, grads, exp_avgs, exp_avg_sqs, steps, lr: float, betas: tuple[float, float], eps: float) -> None:
    """PyTorch's fused Adam kernel over matching lists of tensors (``steps``: each one's count
    after this step, which the kernel only reads)."""
    torch._fused_adam_(params, grads, exp_avgs, exp_avg_sqs, [], steps, amsgrad=False, lr=lr, beta1=betas[0],
                       beta2=betas[1], weight_decay=0.0, eps=eps, maximize=False, grad_scale=None, found_inf=None)


class BackwardStep:
    """One parameter's Adam step, taken by the backward that computes its gradient
    (:meth:`Adam.hand_over`): that backward calls :meth:`begin` once a step for the moments and
    this step's constants, steps the values itself, and may leave some to :meth:`step_views`."""

    def __init__(self, optimiser: Adam, index: int):
        self.optimiser, self.index = optimiser, index
        self.taken = False  # this step's already; zero_grad starts the next

    def begin(self) -> dict:
        """Counts the step; returns ``exp_avg``, ``exp_avg_sq`` (made on the first step), ``lr``,
        ``beta1``, ``beta2``, ``eps`` and ``step`` (the count after this step)."""
        if self.taken:
            raise RuntimeError("Adam: a second backward through the same parameters in one step would step them "
                               "twice; call zero_grad() between steps")
        self.taken = True
        optimiser = self.optimiser
        state = optimiser._state(self.index)
        state["step"] += 1
        return {"exp_avg": state["exp_avg"], "exp_avg_sq": state["exp_avg_sq"], "lr": optimiser.lr,
                "beta1": optimiser.betas[0], "beta2": optimiser.betas[1], "eps": optimiser.eps,
                "step": float(state["step"])}

    def step_views(self, views: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]]) -> None:
        """This step on parts of the parameter: (parameter, gradient, exp_avg, exp_avg_sq) views,
        with PyTorch's fused kernel, after :meth:`begin`."""
        if views:
            step = self.optimiser.state[self.index]["step"]
            fused_adam(*map(list, zip(*views)), [step] * len(views), self.optimiser.lr, self.optimiser.betas,
                       self.optimiser.eps)
