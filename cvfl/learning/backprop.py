"""The gradients of a chain of Linear and ReLU layers (the paper's MLP) written out: autograd's kernels, bit for bit.

A mini-batch of the MLP 784-64-64-10 is little arithmetic: at batch 10, autograd's engine (building the graph,
scheduling its nodes, the Python around ``torch.autograd.grad``) costs more than the matrix products. For the
cross-entropy loss of a chain ``[Flatten,] Linear, ReLU, …, Linear`` this module calls the ATen kernels that
autograd calls for ``nn.functional.cross_entropy(model(x), y)`` (the forward pass of ``nn.functional.linear``,
``relu`` and ``cross_entropy``; the formulas of ``AddmmBackward0``, ``ReluBackward0``, ``LogSoftmaxBackward0`` and
``NllLossBackward0`` in torch's ``derivatives.yaml``), on the same operands in the same memory layouts, so the loss
and every gradient are autograd's bit for bit (``tests/test_local_training.py`` holds them to autograd's, and the
training to ``torch.optim.SGD``'s). Any other model, or one with hooks, trains through autograd.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn.modules import module as module_hooks

from cvfl.learning.models import MLP

__all__ = ["LinearChain", "linear_chain"]

# nn.Module's process-wide hooks: with any of them set, a forward pass must go through the modules
_GLOBAL_HOOKS = (
    "_global_forward_hooks",
    "_global_forward_pre_hooks",
    "_global_backward_hooks",
    "_global_backward_pre_hooks",
)
_MODULE_HOOKS = ("_forward_hooks", "_forward_pre_hooks", "_backward_hooks", "_backward_pre_hooks")


class LinearChain:
    """The Linear layers (W_i, b_i) of a chain ``Linear, ReLU, Linear, …, Linear``, and its loss and gradients."""

    def __init__(self, layers: list[nn.Linear]) -> None:
        self.weights = [layer.weight.detach() for layer in layers]
        self.biases = [layer.bias.detach() for layer in layers]
        self.params = [p for layer in layers for p in (layer.weight, layer.bias)]  # model.parameters()' order
        self._one = torch.ones(())  # autograd.grad's seed of a scalar loss: ones_like(loss)

    @torch.no_grad()
    def loss_and_grads(self, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Return the mean cross-entropy of the chain on (x, y) and its gradient for each of ``params``."""
        aten = torch.ops.aten
        inputs = []  # each Linear layer's input: x, then the ReLU outputs
        h = x
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            inputs.append(h)
            h = torch.addmm(b, h, w.t())  # nn.functional.linear of a 2-D input with a bias
            if i < last:
                h = torch.relu(h)
        log_p = torch.log_softmax(h, 1)  # nn.functional.cross_entropy: log_softmax, then nll_loss (mean)
        loss, total_weight = aten.nll_loss_forward(log_p, y, None, 1, -100)
        g = aten.nll_loss_backward(self._one, log_p, y, None, 1, -100, total_weight)  # NllLossBackward0
        g = aten._log_softmax_backward_data(g, log_p, 1, torch.float32)  # LogSoftmaxBackward0
        grads: list[torch.Tensor] = []
        for i in range(last, -1, -1):  # AddmmBackward0 of addmm(b, h, Wᵀ): Wᵀ is column-major, h row-major
            grads[:0] = [g.t().mm(inputs[i]), g.sum(0)]  # ∂W = (gᵀ h)ᵀᵀ, ∂b = g summed to b's size
            if i > 0:
                g = aten.threshold_backward(g.mm(self.weights[i]), inputs[i], 0)  # ∂h = g W, then ReluBackward0
        return loss, grads


def linear_chain(model: nn.Module, x: torch.Tensor, y: torch.Tensor) -> LinearChain | None:
    """Return the chain of ``model`` if it is cvfl's :class:`~cvfl.learning.models.MLP` or an ``nn.Sequential`` of
    ``[Flatten,] Linear, ReLU, …, Linear`` (every Linear with a bias, float32 on the CPU, contiguous, trainable), with
    no hooks, trained on 2-D float32 ``x`` and int64 ``y``; None for any other (it trains through autograd)."""
    layers = model.layers if type(model) is MLP else model
    if type(layers) is not nn.Sequential or any(getattr(module_hooks, name) for name in _GLOBAL_HOOKS):
        return None
    if x.dtype != torch.float32 or x.dim() != 2 or x.requires_grad or y.dtype != torch.int64 or y.dim() != 1:
        return None
    children = list(layers)
    if children and type(children[0]) is nn.Flatten and (children[0].start_dim, children[0].end_dim) == (1, -1):
        children = children[1:]  # a no-op on 2-D features
    kinds = [type(child) for child in children]
    if not kinds or kinds[::2] != [nn.Linear] * len(kinds[::2]) or kinds[1::2] != [nn.ReLU] * len(kinds[1::2]):
        return None
    if kinds[-1] is not nn.Linear or any(getattr(m, name) for m in model.modules() for name in _MODULE_HOOKS):
        return None
    linears = [child for child in children if isinstance(child, nn.Linear)]
    chain_params = [p for layer in linears for p in (layer.weight, layer.bias) if p is not None]
    model_params = list(model.parameters())
    if len(chain_params) != 2 * len(linears) or len(model_params) != len(chain_params):
        return None
    if any(p is not q for p, q in zip(chain_params, model_params)):
        return None
    if any(
        p.dtype != torch.float32 or p.device.type != "cpu" or not p.is_contiguous() or not p.requires_grad
        for p in chain_params
    ) or any(p._backward_hooks for p in chain_params):
        return None
    return LinearChain(linears)
