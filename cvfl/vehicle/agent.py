"""The vehicle's learning logic: local training and preference evaluation.

The same agent runs inside ``cvfl simulate`` (called directly) and inside a
``cvfl-vehicle`` process (called by its gRPC client); it knows nothing of either.
A malicious agent (an :class:`~cvfl.learning.attacks.Attack`) attacks through what it
reports and sends, the same way in both.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from cvfl.core.config import TrainingConfig
from cvfl.core.seeding import torch_generator
from cvfl.learning.aggregation import Update
from cvfl.learning.attacks import Attack
from cvfl.learning.diversity import gini_simpson
from cvfl.learning.models import get_flat, set_flat
from cvfl.learning.population import VehicleData
from cvfl.learning.task import Task, evaluate_with_loss, train_locally


class VehicleAgent:
    """A vehicle's local data and the two things it does with it: train and evaluate."""

    def __init__(
        self, data: VehicleData, task: Task, training: TrainingConfig, seed: int, attack: Attack | None = None
    ) -> None:
        self.data = data
        self.task = task
        self.training = training
        self.seed = seed
        self.attack = attack
        self._train_x = task.features("train", data.train_indices)
        labels = np.asarray(data.train_labels, dtype=np.int64)
        self._train_y = torch.from_numpy(attack.labels(labels, task.num_classes) if attack else labels)
        self._eval_x = task.features("train", data.eval_indices)  # held-out training images, never scored
        self._eval_y = torch.from_numpy(np.asarray(data.eval_labels, dtype=np.int64))
        self._claim = attack.claim_factor if attack else 1  # sample-inflation claims more than it holds
        self.label_histogram = np.bincount(data.train_labels, minlength=task.num_classes) * self._claim

    @property
    def vehicle_id(self) -> int:
        return self.data.vehicle_id

    @property
    def num_samples(self) -> int:
        """The sample count it reports (Step 1) and weights its updates by."""
        return self.data.num_samples * self._claim

    @property
    def batch_seconds(self) -> float:
        """The compute time per batch it reports (Step 1)."""
        return self.attack.batch_seconds(self.data.batch_seconds) if self.attack else self.data.batch_seconds

    @property
    def gini_simpson(self) -> float:
        return float(gini_simpson(self.label_histogram)[0])

    def train(self, model: nn.Module, params: np.ndarray, model_version: int, round_index: int) -> tuple[Update, float]:
        """Return the update Δθ of ε local epochs from ``params`` (the model received), and the mean training loss."""
        set_flat(model, params)  # w_global of FedProx's proximal term, with training.proximal_mu > 0
        generator = torch_generator(self.seed, "train", round_index, self.vehicle_id)
        loss = train_locally(self.task, model, self._train_x, self._train_y, self.training, generator)
        delta = (get_flat(model) - params).astype(np.float32)
        if self.attack is not None:
            delta = self.attack.poison(delta, round_index, self.vehicle_id)
        return Update(delta, self.num_samples, model_version), float(loss)

    def as_head(self, members: dict[int, Update], round_index: int) -> dict[int, Update]:
        """Return the members' updates this vehicle aggregates as cluster-head (an honest head: all, as sent)."""
        a = self.attack
        if a is None or not a.heads or not a.active(round_index):
            return members
        if a.drops_members():
            return {}
        return {
            m: Update(a.poison(u.delta, round_index, m), u.num_samples, u.model_version) for m, u in members.items()
        }

    def evaluate(self, model: nn.Module, versions: Sequence[np.ndarray]) -> np.ndarray:
        """Return the accuracy of every model version on this vehicle's local data (its preferences)."""
        scores = np.empty(len(versions))
        for i, params in enumerate(versions):
            set_flat(model, params)
            scores[i] = self.task.evaluate(model, self._eval_x, self._eval_y)
        return scores

    def losses(self, model: nn.Module, versions: Sequence[np.ndarray]) -> np.ndarray:
        """Return the task's loss of every model version on the same local data (IFCA's cluster identity: the
        version of least loss); none if the task has no ``loss``."""
        loss = getattr(self.task, "loss", None)
        if loss is None:
            return np.zeros(0)
        values = np.empty(len(versions))
        for i, params in enumerate(versions):
            set_flat(model, params)
            values[i] = loss(model, self._eval_x, self._eval_y)
        return values

    def scores(self, model: nn.Module, versions: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Return (:meth:`evaluate`, :meth:`losses`) of every version, each version loaded once (Step 1's work)."""
        if getattr(self.task, "loss", None) is None:
            return self.evaluate(model, versions), np.zeros(0)
        accuracies, losses = np.empty(len(versions)), np.empty(len(versions))
        for i, params in enumerate(versions):
            set_flat(model, params)
            accuracies[i], losses[i] = evaluate_with_loss(self.task, model, self._eval_x, self._eval_y)
        return accuracies, losses
