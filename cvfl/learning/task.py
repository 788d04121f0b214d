"""What the vehicles learn: a model factory, the data, and the local train/evaluate steps.

The built-in :class:`ImageTask` covers the paper (MNIST / Fashion-MNIST, MLP or
CNN). A user plugs their own by pointing ``run.task`` at ``"module:callable"``;
the callable takes the :class:`~cvfl.core.config.Config` and returns any object
with the attributes of :class:`Task`.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from cvfl.core.config import Config, TrainingConfig
from cvfl.core.errors import ConfigError
from cvfl.core.plugins import build_plugin
from cvfl.learning.models import build_model


@runtime_checkable
class Task(Protocol):
    """The learning task shared by every vehicle and the server."""

    name: str
    num_classes: int
    train_labels: np.ndarray  # (N,) int, used to build the shard partition
    test_labels: np.ndarray  # (M,) int

    def build_model(self) -> nn.Module:
        """Return a new model; its initial parameters come from torch's global seed."""

    def features(self, split: str, indices: np.ndarray) -> torch.Tensor:
        """Return the inputs of ``split`` ("train" or "test") at ``indices``."""

    def train(
        self,
        model: nn.Module,
        features: torch.Tensor,
        labels: torch.Tensor,
        *,
        epochs: int,
        batch_size: int,
        lr: float,
        momentum: float,
        generator: torch.Generator,
        proximal_mu: float = 0.0,
        global_params: Sequence[torch.Tensor] | None = None,
    ) -> float:
        """Train ``model`` in place; return the mean training loss.

        With ``proximal_mu`` µ > 0 the local objective gets FedProx's proximal term µ/2·‖w − w_global‖², with
        ``global_params`` the model the vehicle received (one tensor per ``model.parameters()``). A task that takes
        neither keyword still runs every algorithm but FedProx's (``training.proximal_mu`` > 0 refuses it).
        """

    def evaluate(self, model: nn.Module, features: torch.Tensor, labels: torch.Tensor) -> float:
        """Return the accuracy of ``model`` on (features, labels), in [0, 1]."""

    # Optional: ``release()`` frees the data set once a vehicle holds its own samples; ``loss(model, features,
    # labels) -> float``, the mean loss it trains on, which each vehicle then reports per model version in Step 1
    # (IFCA picks the version of least loss, and refuses a task without it).


def sgd_train(
    model: nn.Module,
    features: torch.Tensor,
    labels: torch.Tensor,
    *,
    epochs: int,
    batch_size: int,
    lr: float,
    momentum: float,
    generator: torch.Generator,
    proximal_mu: float = 0.0,
    global_params: Sequence[torch.Tensor] | None = None,
) -> float:
    """Return the mean cross-entropy loss of ε epochs of mini-batch SGD, training in place.

    With ``proximal_mu`` > 0 each batch minimises FedProx's h(w) = F(w) + µ/2·‖w − w_global‖² (Li et al. 2020,
    eq. 2); the loss returned is F's alone, the same quantity as without the term.
    """
    proximal = proximal_mu > 0
    if proximal and global_params is None:
        raise ValueError(f"proximal_mu = {proximal_mu} needs the global parameters it pulls towards")
    params = [p for p in model.parameters() if p.requires_grad]
    step = _SGDStep(params, lr, momentum)
    model.train()
    total, batches = 0.0, 0
    n = labels.shape[0]
    for _ in range(epochs):
        order = torch.randperm(n, generator=generator)
        for start in range(0, n, batch_size):
            batch = order[start : start + batch_size]
            loss = nn.functional.cross_entropy(model(features[batch]), labels[batch])
            objective = loss + proximal_term(model, global_params, proximal_mu) if proximal else loss
            step(torch.autograd.grad(objective, params, allow_unused=True))
            total += loss.item()
            batches += 1
    return total / max(batches, 1)


class _SGDStep:
    """One step of ``torch.optim.SGD(params, lr, momentum)`` (no dampening, weight decay or Nesterov), the same
    kernels in the same order, so bit for bit its parameters: for each parameter with a gradient g, b = g at its first
    step and b ← µ·b + g after (with momentum µ > 0), then θ ← θ − lr·b (θ ← θ − lr·g without momentum).

    torch's optimizer costs about as much Python per step as a small model's forward and backward pass together (its
    step hooks, ``zero_grad``, the parameter groups), and building the first one imports torch's compiler (seconds);
    the gradients come from ``torch.autograd.grad`` instead of ``.grad``, which no longer needs zeroing.
    """

    def __init__(self, params: Sequence[torch.Tensor], lr: float, momentum: float) -> None:
        self._params = [p.detach() for p in params]  # the parameters' own memory, updated outside autograd
        self._lr = lr
        self._momentum = momentum
        self._buffers: list[torch.Tensor | None] = [None] * len(self._params)

    def __call__(self, grads: Sequence[torch.Tensor | None]) -> None:
        for i, (param, grad) in enumerate(zip(self._params, grads)):
            if grad is None:  # a parameter the loss does not reach: torch.optim skips it too
                continue
            if self._momentum != 0:
                buffer = self._buffers[i]
                if buffer is None:
                    buffer = self._buffers[i] = grad.detach().clone()
                else:
                    buffer.mul_(self._momentum).add_(grad, alpha=1)
                grad = buffer
            param.add_(grad, alpha=-self._lr)


def proximal_term(model: nn.Module, global_params: Sequence[torch.Tensor] | None, mu: float) -> torch.Tensor:
    """Return FedProx's proximal term µ/2·‖w − w_global‖² of ``model``'s parameters w (its gradient: µ(w − w_global))."""
    if global_params is None:
        raise ValueError("the proximal term needs the global parameters")
    params = list(model.parameters())
    if len(params) != len(global_params):
        raise ValueError(f"{len(global_params)} global parameter tensors for a model of {len(params)}")
    squared = sum((((w - g.detach()) ** 2).sum() for w, g in zip(params, global_params)), torch.zeros(()))
    return 0.5 * mu * squared


def takes_proximal(task: Task) -> bool:
    """Return whether ``task.train`` takes FedProx's ``proximal_mu`` and ``global_params`` (by name or ``**kwargs``)."""
    try:
        parameters = inspect.signature(task.train).parameters.values()
    except (TypeError, ValueError):  # a callable without a signature: it cannot be asked
        return False
    names = {p.name for p in parameters}
    return any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters) or {"proximal_mu", "global_params"} <= names


def train_locally(
    task: Task,
    model: nn.Module,
    features: torch.Tensor,
    labels: torch.Tensor,
    training: TrainingConfig,
    generator: torch.Generator,
) -> float:
    """Return the mean training loss of the local training ``training`` asks for, from ``model``'s parameters (the
    model received: with ``training.proximal_mu`` > 0 FedProx's w_global), training ``model`` in place."""
    t = training
    extra: dict = {}
    if t.proximal_mu > 0:  # with µ = 0 the task is called as before FedProx: bit for bit the same training
        extra = {"proximal_mu": t.proximal_mu, "global_params": [p.detach().clone() for p in model.parameters()]}
    return task.train(
        model,
        features,
        labels,
        epochs=t.local_epochs,
        batch_size=t.batch_size,
        lr=t.lr,
        momentum=t.momentum,
        generator=generator,
        **extra,
    )


@torch.no_grad()
def accuracy(model: nn.Module, features: torch.Tensor, labels: torch.Tensor) -> float:
    """Return the share of ``labels`` that ``model`` predicts, in [0, 1]."""
    if labels.shape[0] == 0:
        return 0.0
    model.eval()
    return _share_predicted(model(features), labels)


@torch.no_grad()
def mean_cross_entropy(model: nn.Module, features: torch.Tensor, labels: torch.Tensor) -> float:
    """Return the mean cross-entropy loss of ``model`` on (features, labels), the loss :func:`sgd_train` descends."""
    if labels.shape[0] == 0:
        return 0.0
    model.eval()
    return float(nn.functional.cross_entropy(model(features), labels))


def _share_predicted(logits: torch.Tensor, labels: torch.Tensor) -> float:
    return float((logits.argmax(dim=1) == labels).float().mean())


def evaluate_with_loss(
    task: Task, model: nn.Module, features: torch.Tensor, labels: torch.Tensor
) -> tuple[float, float]:
    """Return (``task.evaluate``, ``task.loss``) of ``model`` on (features, labels); with the built-in
    :func:`accuracy` and :func:`mean_cross_entropy` both come from one forward pass (the same logits, so the same two
    numbers as the two calls)."""
    evaluate, loss = task.evaluate, getattr(task, "loss", None)
    if loss is None:
        raise ValueError(f"task {task.name!r} has no loss()")
    if evaluate is accuracy and loss is mean_cross_entropy:
        return _accuracy_and_cross_entropy(model, features, labels)
    return evaluate(model, features, labels), loss(model, features, labels)


@torch.no_grad()
def _accuracy_and_cross_entropy(model: nn.Module, features: torch.Tensor, labels: torch.Tensor) -> tuple[float, float]:
    if labels.shape[0] == 0:
        return 0.0, 0.0
    model.eval()
    logits = model(features)
    return _share_predicted(logits, labels), float(nn.functional.cross_entropy(logits, labels))


class ImageTask:
    """28×28 grey-image classification (MNIST, Fashion-MNIST) with the paper's models."""

    def __init__(self, dataset, model_name: str) -> None:
        self.name = f"{dataset.name}-{model_name}"
        self.model_name = model_name
        self.num_classes = int(dataset.num_classes)
        self.train_labels = np.asarray(dataset.train_labels, dtype=np.int64)
        self.test_labels = np.asarray(dataset.test_labels, dtype=np.int64)
        # Kept as the data set's uint8 arrays (shared, not copied); only the requested
        # rows become floats, so a vehicle process holds its own samples in float32 only.
        self._images = {"train": dataset.train_images, "test": dataset.test_images}

    def build_model(self) -> nn.Module:
        return build_model(self.model_name, self.num_classes)

    def features(self, split: str, indices: np.ndarray) -> torch.Tensor:
        rows = self._images[split][np.asarray(indices, dtype=np.int64)].reshape(-1, 784)
        return torch.from_numpy(rows.astype(np.float32) / np.float32(255.0))

    def release(self) -> None:
        """Drop the data set; ``features`` cannot be called afterwards (train/evaluate still work)."""
        from cvfl.learning.datasets import clear_cache

        self._images = {}
        clear_cache()

    train = staticmethod(sgd_train)
    evaluate = staticmethod(accuracy)
    loss = staticmethod(mean_cross_entropy)


def load_task(config: Config) -> Task:
    """Return the task the config names: a user's ``run.task`` or the built-in image task; ConfigError in one line
    if the task cannot train as the config asks (FedProx's proximal term)."""
    if config.run.task:
        task = _import_task(config.run.task, config)
        mu = config.training.proximal_mu
        if mu > 0 and not takes_proximal(task):
            raise ConfigError(
                f"training.proximal_mu = {mu} (FedProx) needs a task whose train() takes proximal_mu and "
                f"global_params; run.task = {config.run.task!r}'s does not: add them (docs/algorithms.md) "
                f"or set training.proximal_mu=0"
            )
        return task
    from cvfl.learning.datasets import load_dataset

    dataset = load_dataset(config.run.dataset, config.run.data_dir or None)
    return ImageTask(dataset, config.run.model)


def _import_task(path: str, config: Config) -> Task:
    return build_plugin(
        path,
        "run.task",
        config,
        ("name", "num_classes", "train_labels", "test_labels", "build_model", "features", "train", "evaluate"),
    )
