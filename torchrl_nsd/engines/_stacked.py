"""Many seeds' copies of one ``nn.Module`` applied as one batched call (the seed engine's policy).

:func:`stacked_module` is ``vmap(functional_call(module, ...))`` over parameters stacked on a
leading seed dimension, with a fast path for an MLP's layers (one ``baddbmm`` per
``nn.Linear`` over the seeds). A batch of one seed is padded to two: a lone seed's GEMMs then
take the path (and the roundings) of a batch of many.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.func import functional_call, vmap
from torchrl.modules import MLP

__all__ = ["stacked_forward", "stacked_module"]

# activations whose in-place form autograd differentiates from the result alone (as the
# out-of-place one), so they may overwrite a Linear's output (see stacked_module)
_IN_PLACE = {nn.Tanh: torch.Tensor.tanh_}


def stacked_module(module: nn.Module, params: dict, prefix: str = ""):
    """``module`` with stacked parameters ``params[name]`` of shape ``[S, ...]``, as a function of ``x``.

    The same as ``vmap(functional_call(module, ...))``, which it falls back to, with a fast
    path for the layers of an MLP: ``nn.Linear`` as one ``baddbmm`` over the seeds (about
    twice as fast as vmap's batching rule on these shapes) and parameter-free modules
    (activations) applied directly. Built once per set of parameters and applied many times
    (the rollout applies it at every step): the weights' transposes and the biases' views
    are made here, once, so a step runs (and its backward goes through) only the layers'
    own operations.
    """
    if type(module) in (nn.Sequential, MLP):
        single = next(iter(params.values())).shape[0] == 1
        layers, previous = [], None
        for name, child in module.named_children():
            layer = stacked_module(child, params, f"{prefix}{name}.")
            in_place = _IN_PLACE.get(type(child))
            if in_place is not None and type(previous) is nn.Linear and not single and not (
                child._forward_hooks or child._forward_pre_hooks
            ):
                # the activation in place on the Linear's fresh output: the same numbers without
                # a new [S, M, width] tensor per layer and step (measured ~30% less time for the
                # MLP forward of 200 steps at S = 50, whose activations the backward keeps)
                layer = in_place
            layers.append(layer)
            previous = child

        def forward(x):
            for layer in layers:
                x = layer(x)
            return x

        return forward
    if type(module) is nn.Linear:
        w, b = params[f"{prefix}weight"], params.get(f"{prefix}bias")
        wt, bias, out_dim = w.transpose(1, 2), None if b is None else b.unsqueeze(1), w.shape[1]
        single = w.shape[0] == 1
        if single:  # a batch of one takes another GEMM path with other roundings: pad to two
            wt = wt.expand(2, -1, -1)
            bias = None if bias is None else bias.expand(2, -1, -1)

        def linear(x):
            flat = x if x.ndim == 3 else x.reshape(x.shape[0], -1, x.shape[-1])  # [S, M, in]
            if single:
                flat = flat.expand(2, -1, -1)
            out = torch.bmm(flat, wt) if bias is None else torch.baddbmm(bias, flat, wt)
            if single:
                out = out[:1]
            return out if x.ndim == 3 else out.reshape(*x.shape[:-1], out_dim)

        return linear
    if next(module.parameters(recurse=True), None) is None and not list(module.buffers()):
        return module  # activation: elementwise, nothing per seed
    own = {k[len(prefix):]: v for k, v in params.items() if k.startswith(prefix)}
    return lambda x: vmap(lambda p, y: functional_call(module, p, (y,)))(own, x)


def stacked_forward(module: nn.Module, params: dict, x: torch.Tensor, prefix: str = ""):
    """``module`` applied once with stacked parameters ``params[name]`` (``[S, ...]``) to ``x``.

    Examples:
        Two "seeds" of a small MLP, against ``vmap`` over ``functional_call``:

        >>> net = nn.Sequential(nn.Linear(3, 4), nn.Tanh(), nn.Linear(4, 2))
        >>> params = {k: torch.stack([v.detach(), 2 * v.detach()]) for k, v in net.named_parameters()}
        >>> x = torch.randn(2, 5, 3)
        >>> ref = vmap(lambda p, y: functional_call(net, p, (y,)))(params, x)
        >>> torch.allclose(stacked_forward(net, params, x), ref, atol=1e-6)
        True
    """
    return stacked_module(module, params, prefix)(x)
