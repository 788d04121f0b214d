"""A vehicle's local training and Step 1 scores: the definitions they are held to, bit for bit.

``sgd_train`` is ε epochs of mini-batch SGD with momentum as ``torch.optim.SGD`` defines it (for each parameter with
gradient g: b ← g at the first step, b ← µ·b + g after, θ ← θ − lr·b), on the cross-entropy loss, each epoch in the
order ``torch.randperm(n, generator)``; the reference below is that loop written with torch's optimizer.
"""

import subprocess
import sys

import numpy as np
import pytest
import torch
from torch import nn

from cvfl.learning.models import build_model, get_flat, set_flat
from cvfl.learning.task import (
    accuracy,
    evaluate_with_loss,
    mean_cross_entropy,
    proximal_term,
    sgd_train,
)


def torch_sgd(model, x, y, *, epochs, batch_size, lr, momentum, seed, mu=0.0, global_params=None):
    """Return the mean loss of the loop as torch's optimizer runs it, training ``model`` in place."""
    generator = torch.Generator().manual_seed(seed)
    optimizer = torch.optim.SGD(model.parameters(), lr=lr, momentum=momentum)
    total, batches = 0.0, 0
    model.train()
    for _ in range(epochs):
        order = torch.randperm(y.shape[0], generator=generator)
        for start in range(0, y.shape[0], batch_size):
            batch = order[start : start + batch_size]
            optimizer.zero_grad()
            loss = nn.CrossEntropyLoss()(model(x[batch]), y[batch])
            objective = loss + proximal_term(model, global_params, mu) if mu > 0 else loss
            objective.backward()
            optimizer.step()
            total += loss.item()
            batches += 1
    return total / batches


def data(n=83, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 784, generator=g), torch.randint(0, 10, (n,), generator=g)


@pytest.mark.parametrize("name", ["mlp", "cnn"])
@pytest.mark.parametrize("momentum", [0.0, 0.5, 0.9])
def test_local_training_is_torch_sgd_bit_for_bit(name, momentum):
    torch.manual_seed(0)
    model = build_model(name)
    start = get_flat(model)
    x, y = data()
    kwargs = dict(epochs=2, batch_size=7, lr=0.05, momentum=momentum)  # 83 = 11·7 + 6: a short last batch
    expected_loss = torch_sgd(model, x, y, seed=3, **kwargs)
    expected = get_flat(model)
    set_flat(model, start)
    loss = sgd_train(model, x, y, generator=torch.Generator().manual_seed(3), **kwargs)
    assert np.array_equal(get_flat(model), expected)
    assert loss == expected_loss
    assert not np.array_equal(expected, start)


def test_fedprox_local_training_is_torch_sgd_on_the_proximal_objective_bit_for_bit():
    torch.manual_seed(0)
    model = build_model("mlp")
    start = get_flat(model)
    anchor = [p.detach().clone() for p in model.parameters()]
    x, y = data()
    kwargs = dict(epochs=1, batch_size=10, lr=0.05, momentum=0.5)
    expected_loss = torch_sgd(model, x, y, seed=4, mu=0.1, global_params=anchor, **kwargs)
    expected = get_flat(model)
    set_flat(model, start)
    generator = torch.Generator().manual_seed(4)
    loss = sgd_train(model, x, y, generator=generator, proximal_mu=0.1, global_params=anchor, **kwargs)
    assert np.array_equal(get_flat(model), expected)
    assert loss == expected_loss


def test_a_frozen_parameter_is_left_as_torch_sgd_leaves_it():
    torch.manual_seed(0)
    model = build_model("mlp")
    frozen = model.layers[1].weight
    frozen.requires_grad_(False)
    before = frozen.detach().clone()
    x, y = data()
    sgd_train(model, x, y, epochs=1, batch_size=10, lr=0.1, momentum=0.5, generator=torch.Generator().manual_seed(0))
    assert torch.equal(frozen, before)


def test_step_1_scores_are_the_accuracy_and_the_loss_of_separate_passes():
    torch.manual_seed(0)
    model = build_model("mlp")
    x, y = data(n=150, seed=5)

    class Image:  # the built-in pair: one forward pass gives both
        name, evaluate, loss = "image", staticmethod(accuracy), staticmethod(mean_cross_entropy)

    class Own:  # a task's own evaluate: called as it is
        name, loss = "own", staticmethod(mean_cross_entropy)

        @staticmethod
        def evaluate(model, features, labels):
            return 0.25

    assert evaluate_with_loss(Image(), model, x, y) == (accuracy(model, x, y), mean_cross_entropy(model, x, y))
    assert evaluate_with_loss(Own(), model, x, y) == (0.25, mean_cross_entropy(model, x, y))
    assert evaluate_with_loss(Image(), model, x[:0], y[:0]) == (0.0, 0.0)


def test_training_never_imports_torchs_compiler():
    """Building torch's first optimizer imports its compiler stack (seconds, in every worker's first round)."""
    code = (
        "import sys, torch\n"
        "from cvfl.learning.models import build_model\n"
        "from cvfl.learning.task import sgd_train\n"
        "x, y = torch.rand(20, 784), torch.randint(0, 10, (20,))\n"
        "sgd_train(build_model('mlp'), x, y, epochs=1, batch_size=10, lr=0.1, momentum=0.5,"
        " generator=torch.Generator().manual_seed(0))\n"
        "print('torch._dynamo' in sys.modules)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False"


def test_a_vehicles_step_1_scores_are_its_evaluations_and_losses_of_every_version():
    from cvfl.learning.population import VehicleData
    from cvfl.vehicle.agent import VehicleAgent
    from tests.blobs import Blobs
    from tests.conftest import blobs_config

    task = Blobs()
    data = VehicleData(
        0, np.arange(0, 3000, 7), task.train_labels[::7], np.arange(3, 3000, 11), task.train_labels[3::11], 0, 0.005
    )
    agent = VehicleAgent(data, task, blobs_config().training, seed=0)
    model = task.build_model()
    versions = []
    for seed in range(3):
        torch.manual_seed(seed)
        versions.append(get_flat(task.build_model()))
    accuracies, losses = agent.scores(model, versions)
    assert np.array_equal(accuracies, agent.evaluate(model, versions))
    assert np.array_equal(losses, agent.losses(model, versions))
    assert len(set(losses)) == 3
