"""The paper's two models (§V-A) and the flat-vector view of their parameters.

Both return logits and are trained with cross-entropy: the authors' code applies
softmax before NLLLoss (MLP) or feeds logits to NLLLoss (CNN); neither is done here.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
from torch import nn


class MLP(nn.Module):
    """Multi-layer perceptron 784-64-64-10 with ReLU (paper §V-A)."""

    def __init__(self, num_classes: int = 10) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            nn.Flatten(),
            nn.Linear(784, 64),
            nn.ReLU(),
            nn.Linear(64, 64),
            nn.ReLU(),
            nn.Linear(64, num_classes),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


class CNN(nn.Module):
    """conv5x5(10)-pool-conv5x5(20)-pool-fc50-fc10 with ReLU (paper §V-A)."""

    def __init__(self, num_classes: int = 10) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            nn.Unflatten(1, (1, 28, 28)),
            nn.Conv2d(1, 10, kernel_size=5),
            nn.MaxPool2d(2),
            nn.ReLU(),
            nn.Conv2d(10, 20, kernel_size=5),
            nn.MaxPool2d(2),
            nn.ReLU(),
            nn.Flatten(),
            nn.Linear(320, 50),
            nn.ReLU(),
            nn.Linear(50, num_classes),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x.flatten(1))


MODEL_FACTORIES = {"mlp": MLP, "cnn": CNN}


def build_model(name: str, num_classes: int = 10) -> nn.Module:
    """Return a freshly initialised model by name (``mlp`` or ``cnn``)."""
    try:
        return MODEL_FACTORIES[name](num_classes)
    except KeyError:
        raise ValueError(f"unknown model {name!r}; choose one of {', '.join(MODEL_FACTORIES)}") from None


def get_flat(model: nn.Module) -> np.ndarray:
    """Return the model's parameters as one float32 vector (a copy)."""
    return torch.nn.utils.parameters_to_vector(model.parameters()).detach().numpy().copy()


def set_flat(model: nn.Module, flat: np.ndarray) -> None:
    """Load a flat float32 vector into the model's parameters in place."""
    expected = sum(p.numel() for p in model.parameters())
    if flat.shape != (expected,):
        raise ValueError(f"parameter vector has shape {flat.shape}, the model needs ({expected},)")
    source = _read_only_tensor(np.require(flat, np.float32, ["C"]))
    offset = 0
    with torch.no_grad():
        for p in model.parameters():
            # copy_, not vector_to_parameters: that one makes the parameters views of
            # ``flat``, so training would silently overwrite the caller's array.
            p.copy_(source[offset : offset + p.numel()].view_as(p))
            offset += p.numel()


def _read_only_tensor(array: np.ndarray) -> torch.Tensor:
    """Return a tensor viewing ``array``, which may be read-only (a model shared by a host's vehicles): it is only
    read from, so it is not copied first."""
    if array.flags.writeable:
        return torch.from_numpy(array)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "The given NumPy array is not writable")
        return torch.from_numpy(array)


def serialized_size_bits(model: nn.Module) -> int:
    """Return the size of the model's float32 parameters on the wire, in bits."""
    return 32 * sum(p.numel() for p in model.parameters())
