"""One fused Adam kernel for the optimisers of several estimators, where that is exactly ``optimizer.step()``.

Every estimator owns a ``torch.optim.Adam(fused=True)``. ``optimizer.step()`` costs far
more in Python (hooks, state checks, grouping) than its one fused kernel on a few small
tensors, once per estimator. The kernel is element-wise per tensor, so running it once on
the parameters of several optimisers with the same hyper-parameters gives bit for bit the
values each ``step()`` gives. :func:`step_all` does that for every optimiser it can prove
plain (a default Adam with state, no hooks, no patched ``step``, no AMP scaling) and
leaves the others, and every first step (where Adam creates its state), to ``step()``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch.optim import optimizer as _optimizer

_FLAGS = ("amsgrad", "maximize", "capturable", "differentiable", "foreach")
_KERNELS = all(hasattr(torch, k) for k in ("_fused_adam_", "_fused_adamw_"))
"""torch's fused Adam kernels are private: without them every optimiser takes its own ``step()``."""


def _plain(opt: torch.optim.Optimizer) -> list[torch.Tensor] | None:
    """The parameters with gradients of ``opt`` if one fused kernel call is exactly its ``step()``, else ``None``."""
    if type(opt) is not torch.optim.Adam or len(opt.param_groups) != 1 or "step" in opt.__dict__:
        return None
    if opt._optimizer_step_pre_hooks or opt._optimizer_step_post_hooks or getattr(opt, "grad_scale", None) is not None:
        return None
    g = opt.param_groups[0]
    if not g.get("fused") or any(g.get(f) for f in _FLAGS) or not isinstance(g["lr"], float):
        return None
    params = [p for p in g["params"] if p.grad is not None]
    if not params or any(p.grad.is_sparse or "step" not in opt.state.get(p, ()) for p in params):
        return None  # a first step creates the state: Adam's own step does that
    return params


def step_all(optimizers: Sequence[torch.optim.Optimizer]) -> list[int]:
    """Step every plain optimiser of ``optimizers`` through shared fused kernels.

    :param optimizers: the optimisers to step (each exactly once).
    :return: the indices of those not stepped here (the caller calls their ``step()``).
    """
    if not _KERNELS or _optimizer._global_optimizer_pre_hooks or _optimizer._global_optimizer_post_hooks:
        return list(range(len(optimizers)))
    batches: dict[tuple[Any, ...], list[list[torch.Tensor]]] = {}
    rest = []
    for i, opt in enumerate(optimizers):
        params = _plain(opt)
        if params is None:
            rest.append(i)
            continue
        g = opt.param_groups[0]
        key = (g["lr"], *g["betas"], g["eps"], g["weight_decay"], g.get("decoupled_weight_decay", False), params[0].device, params[0].dtype)
        if any(p.device != key[-2] or p.dtype != key[-1] for p in params):
            rest.append(i)
            continue
        lists = batches.setdefault(key, [[], [], [], [], []])
        for p in params:
            st = opt.state[p]
            for lst, t in zip(lists, (p, p.grad, st["exp_avg"], st["exp_avg_sq"], st["step"])):
                lst.append(t)
    with torch.no_grad():
        for (lr, beta1, beta2, eps, wd, decoupled, _, _), (params, grads, avgs, sqs, steps) in batches.items():
            torch._foreach_add_(steps, 1)
            (torch._fused_adamw_ if decoupled else torch._fused_adam_)(
                params, grads, avgs, sqs, [], steps, amsgrad=False, lr=lr, beta1=beta1, beta2=beta2,
                weight_decay=wd, eps=eps, maximize=False, grad_scale=None, found_inf=None,
            )
    return rest
