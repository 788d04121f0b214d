"""A user's own task plugged in by import path (``run.task``)."""

import sys
import textwrap

import pytest

from cvfl.common.config import load_config
from cvfl.common.errors import ConfigError
from cvfl.common.task import load_task
from cvfl.simulation import run_simulation

TASK_MODULE = textwrap.dedent(
    '''
    import numpy as np
    import torch
    from torch import nn
    from cvfl.common.task import accuracy, sgd_train

    CALLS = {"train": 0}

    class Blobs:
        """Ten Gaussian blobs in 8 dimensions: learnable in a few rounds."""

        name = "blobs"
        num_classes = 10

        def __init__(self):
            rng = np.random.default_rng(0)
            centres = rng.normal(scale=3.0, size=(10, 8))
            self.train_labels = np.repeat(np.arange(10), 300)
            self.test_labels = np.repeat(np.arange(10), 100)
            self._x = {
                "train": torch.tensor(centres[self.train_labels] + rng.normal(size=(3000, 8)), dtype=torch.float32),
                "test": torch.tensor(centres[self.test_labels] + rng.normal(size=(1000, 8)), dtype=torch.float32),
            }

        def build_model(self):
            return nn.Sequential(nn.Linear(8, 16), nn.ReLU(), nn.Linear(16, 10))

        def features(self, split, indices):
            return self._x[split][torch.as_tensor(np.asarray(indices, dtype=np.int64))]

        def train(self, model, features, labels, **kwargs):
            CALLS["train"] += 1
            return sgd_train(model, features, labels, **kwargs)

        evaluate = staticmethod(accuracy)

    def make_task(config):
        return Blobs()

    def not_a_task(config):
        return object()
    '''
)


@pytest.fixture
def task_module(tmp_path, monkeypatch):
    (tmp_path / "user_blobs.py").write_text(TASK_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield
    sys.modules.pop("user_blobs", None)


def test_a_user_task_runs_through_the_whole_engine(task_module):
    config = load_config(None, ["run.task=user_blobs:make_task", "data.num_shards=60", "data.max_shards=8"],
                         rounds=4, vehicles=8, seed=0)
    history, summary = run_simulation(config)
    import user_blobs

    assert user_blobs.CALLS["train"] == sum(m["n_cluster_heads"] + m["n_members"] for m in history)
    assert summary["final_test_accuracy"] > 0.5  # ten separable blobs; chance is 0.1


@pytest.mark.parametrize(
    "path, message",
    [("user_blobs", "expected 'module:callable'"), ("user_blobs:absent", "cannot be imported"),
     ("no_such_module:make", "cannot be imported"), ("user_blobs:not_a_task", "returned an object without")],
)
def test_bad_task_paths_are_clear_errors(task_module, path, message):
    with pytest.raises(ConfigError, match=message):
        load_task(load_config(None, [f"run.task={path}"]))
