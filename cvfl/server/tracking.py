"""Experiment tracking: every round's metrics, as the run goes, in TensorBoard and in MLflow (docs/tracking.md).

``metrics.jsonl`` is the run's record; a tracking store holds a copy of it, so a store never costs the run its
outputs. What a store cannot do is refused before the run starts (:func:`check_tracking`: a missing extra, a
directory that cannot be written, an MLflow server that does not answer); a store that fails later is warned
about once and dropped, and the run goes on. The run's ``tracking.json`` names its TensorBoard directory and
MLflow run: a resumed run continues them and first writes what the store lacks of metrics.jsonl's rounds.

The stores see the same rounds: every field of a round's metrics that is a number (a bool as 0 or 1), at
step = the round; lists (``cluster_heads``, ``uploads``, …) and strings are left out, their counts are fields of
their own (``n_cluster_heads``); a NaN (``train_loss`` of a round nobody trained in) is written as NaN.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import numbers
import os
import queue
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from contextlib import suppress
from itertools import count
from pathlib import Path
from typing import Any, Protocol
from urllib.parse import unquote, urlsplit

from cvfl.core.config import Config, to_dict
from cvfl.core.errors import ConfigError, OutputDirError, PeerUnreachable

INSTALL_HINT = "pip install 'cvfl[tracking]'"
STATE = "tracking.json"  # in the run's directory: its TensorBoard directory and MLflow run, for --resume
Plot = Callable[[Path, Path], object]  # (the run's directory, the PNG to write): cvfl plot's figure of the run
log = logging.getLogger("cvfl.tracking")


def numeric_fields(metrics: dict) -> dict[str, float]:
    """Return the fields of one round's metrics that are numbers (bools as 0/1), but ``round``: it is the step."""
    return {key: float(value) for key, value in metrics.items() if key != "round" and isinstance(value, numbers.Real)}


def config_params(config: Config) -> dict[str, str]:
    """Return the run's configuration as MLflow params: ``section.key`` → the value (a string as it is, any other
    value as JSON: ``true``, ``0.01``), the tracking section left out."""
    return {
        f"{section}.{key}": value if isinstance(value, str) else json.dumps(value)
        for section, keys in to_dict(config).items()
        if section != "tracking"
        for key, value in keys.items()
    }


def mlflow_uri(value: str) -> str:
    """Return the tracking URI of ``tracking.mlflow``: a path, or a ``file:`` URI, as the ``file://`` URI of its
    absolute path; any other URI as given."""
    parts = urlsplit(value)
    if parts.scheme in ("", "file"):
        return Path(unquote(parts.path) if parts.scheme else value).expanduser().resolve().as_uri()
    return value


def store_directory(uri: str) -> Path | None:
    """Return the directory of a file store's URI (of :func:`mlflow_uri`), or None for a tracking server."""
    parts = urlsplit(uri)
    return Path(unquote(parts.path)) if parts.scheme == "file" else None


def _require(config: Config) -> None:
    """Raise ConfigError in one line if a tracking store is asked for and its package is not installed."""
    asked = [
        (key, module)
        for key, value, module in (
            ("tracking.tensorboard", config.tracking.tensorboard, "tensorboard"),
            ("tracking.mlflow", config.tracking.mlflow, "mlflow"),
        )
        if value
    ]
    for key, module in asked:
        if importlib.util.find_spec(module) is None:
            raise ConfigError(f"{key} needs {module}, an optional extra of cvfl: {INSTALL_HINT}")


def _writable(directory: Path, key: str, value: str) -> None:
    """Create ``directory`` (the store of ``key`` = ``value``) and check that a file can be written in it."""
    if directory.exists() and not directory.is_dir():
        raise OutputDirError(f"{key} = {value!r} is a file, not a directory: give a directory for the store")
    try:
        directory.mkdir(parents=True, exist_ok=True)
        tempfile.NamedTemporaryFile(dir=directory, prefix=".write-test-").close()
    except OSError as exc:
        raise OutputDirError(f"{key} = {value!r}: cannot write to {directory}: {exc.strerror or exc}") from None


def _mlflow_client(uri: str):
    """Return an ``MlflowClient`` of ``uri``; the environment's MLflow settings win over cvfl's defaults."""
    if store_directory(uri) is not None:
        # MLflow 3 keeps the file store in maintenance and refuses it by default; it is the offline store the
        # extra (mlflow-skinny, no database backend) can write (docs/tracking.md)
        os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")
    # MLflow 3 sends usage telemetry to its makers' servers from a thread of its own and keeps an installation id
    # in ~/.config/mlflow: a run of cvfl talks only to the stores it names (docs/decisions.md #232)
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "2")  # a store that is down is dropped within seconds
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "10")
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=uri)


def _first_line(exc: BaseException) -> str:
    text = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    return text if len(text) <= 300 else text[:297] + "..."


def check_tracking(config: Config) -> None:
    """Return None if the run's tracking stores can be written; else raise the one-line error the run would get.

    A missing extra is a ConfigError, a directory that is a file or cannot be written an OutputDirError, an
    MLflow store that cannot be opened or does not answer a PeerUnreachable. Creates the stores' directories
    (empty) and, in MLflow, the run's experiment; writes nothing of the run. Run it before the run's start-up.
    """
    _require(config)
    tracking = config.tracking
    if tracking.tensorboard:
        _writable(Path(tracking.tensorboard).expanduser().resolve(), "tracking.tensorboard", tracking.tensorboard)
    if not tracking.mlflow:
        return
    if not tracking.mlflow_experiment.strip():
        raise ConfigError("tracking.mlflow_experiment is empty: name the MLflow experiment (default cvfl)")
    uri = mlflow_uri(tracking.mlflow)
    if (directory := store_directory(uri)) is not None:
        _writable(directory, "tracking.mlflow", tracking.mlflow)
    try:
        _experiment_id(_mlflow_client(uri), tracking.mlflow_experiment)
    except ImportError as exc:
        raise ConfigError(f"tracking.mlflow = {tracking.mlflow!r}: {_first_line(exc)} ({INSTALL_HINT})") from None
    except Exception as exc:  # noqa: BLE001 - whatever the store says, the run must not start on it
        raise PeerUnreachable(
            f"tracking.mlflow = {tracking.mlflow!r}: the MLflow store cannot be used: {_first_line(exc)}"
        ) from None


def _experiment_id(client: Any, name: str) -> str:
    """Return the id of the MLflow experiment ``name``, created if missing (by this process or a parallel one)."""
    found = client.get_experiment_by_name(name)
    if found is None:
        try:
            return str(client.create_experiment(name))
        except Exception:  # another run of the sweep created it first
            found = client.get_experiment_by_name(name)
            if found is None:
                raise
    return str(found.experiment_id)


class Sink(Protocol):
    """A tracking store: started with the rounds run so far, given each round, finished with the summary."""

    name: str  # its key in tracking.json
    label: str  # how a warning names it

    def start(self, config: Config, run_dir: Path, previous: Sequence[dict], stored: dict) -> dict:
        """Open the store (continuing ``stored``, this sink's part of tracking.json, where it fits); write the
        rounds of ``previous`` it lacks; return what tracking.json is to keep of it."""
        ...

    def round(self, metrics: dict) -> None: ...

    def finish(self, summary: dict, run_dir: Path) -> None: ...

    def stop(self, status: str, failed: bool) -> None:
        """The run stopped before its end: ``status`` (``failed``, ``stopped``); ``failed``: by an error."""
        ...


class TensorBoardSink:
    """Event files in ``ROOT/<run name>/`` (a name taken by another run gets ``-2``, ``-3``, …): each numeric field
    of the metrics a scalar at step = round. Scalars are 32-bit floats in TensorBoard."""

    name = "tensorboard"

    def __init__(self, root: str) -> None:
        self.root = Path(root).expanduser().resolve()
        self.label = f"TensorBoard ({root})"
        self.writer: Any = None

    def start(self, config: Config, run_dir: Path, previous: Sequence[dict], stored: dict) -> dict:
        from torch.utils.tensorboard import SummaryWriter

        own = stored.get("dir") if stored.get("root") == str(self.root) else None
        if not isinstance(own, str) or not Path(own).resolve().is_relative_to(self.root):
            own = None  # tracking.json is read back from disk: it names a directory of this root or none
        directory = Path(own) if own else _unused(self.root / (config.tracking.run_name or run_dir.resolve().name))
        # purge_step=1: readers drop what an earlier writer of this directory wrote (the run before a --resume
        # or a --force); the rounds so far are written again, so the directory holds metrics.jsonl's rounds
        self.writer = SummaryWriter(str(directory), purge_step=1)
        for metrics in previous:
            self._scalars(metrics)
        self.writer.flush()
        return {"root": str(self.root), "dir": str(directory)}

    def _scalars(self, metrics: dict) -> None:
        for key, value in numeric_fields(metrics).items():
            self.writer.add_scalar(key, value, metrics["round"])

    def round(self, metrics: dict) -> None:
        self._scalars(metrics)
        self.writer.flush()  # a `tensorboard --logdir` open on it shows the round now

    def finish(self, summary: dict, run_dir: Path) -> None:
        self.writer.close()

    def stop(self, status: str, failed: bool) -> None:
        self.writer.close()


def _unused(directory: Path) -> Path:
    """Return ``directory`` if it holds nothing, else the first of ``directory-2``, ``-3``, … that holds nothing."""
    candidate = directory
    for suffix in count(2):
        if not candidate.exists() or not any(candidate.iterdir()):
            return candidate
        candidate = directory.with_name(f"{directory.name}-{suffix}")
    raise AssertionError("unreachable")  # count() never ends


class MlflowSink:
    """One MLflow run: the configuration as params, each round's numeric fields as metrics at step = round, tags
    (algorithm, seed, status, the run's directory), and at the end the artifacts config.toml, metrics.jsonl,
    summary.json and plot.png (the figure of ``cvfl plot``, when the caller gives ``plot``)."""

    name = "mlflow"
    ARTIFACTS = ("config.toml", "metrics.jsonl", "summary.json")

    def __init__(self, uri: str, experiment: str, plot: Plot | None = None) -> None:
        self.uri = mlflow_uri(uri)
        self.experiment = experiment
        self.plot = plot
        self.label = f"MLflow ({uri})"
        self.client: Any = None
        self.run_id = ""

    def start(self, config: Config, run_dir: Path, previous: Sequence[dict], stored: dict) -> dict:
        from cvfl import __version__

        self.client = _mlflow_client(self.uri)
        experiment_id = _experiment_id(self.client, self.experiment)
        self.run_id = stored.get("run_id", "") if previous and stored.get("uri") == self.uri else ""
        if not isinstance(self.run_id, str) or not self.run_id.isalnum():
            self.run_id = ""  # read back from disk: an MLflow run id is a hex string
        have: dict[str, set[int]] = {}
        if self.run_id and self._exists(self.run_id, experiment_id):  # a resumed run: the same MLflow run goes on
            self.client.update_run(self.run_id, status="RUNNING")
            keys = {key for metrics in previous for key in numeric_fields(metrics)}
            have = {key: {m.step for m in self.client.get_metric_history(self.run_id, key)} for key in keys}
        else:
            name = config.tracking.run_name or run_dir.resolve().name
            tags = {"algorithm": config.run.algorithm, "seed": str(config.run.seed), "cvfl_version": __version__}
            tags |= {"run_dir": str(run_dir.resolve())}
            self.run_id = self.client.create_run(experiment_id, run_name=name, tags=tags).info.run_id
            self._params(config)
        self.client.set_tag(self.run_id, "status", "running")
        self._metrics(previous, have)
        return {"uri": self.uri, "experiment_id": experiment_id, "run_id": self.run_id}

    def _exists(self, run_id: str, experiment_id: str) -> bool:
        try:
            info = self.client.get_run(run_id).info
            return info.lifecycle_stage == "active" and str(info.experiment_id) == experiment_id
        except Exception:  # noqa: BLE001 - a run deleted, or of another store: start a new one
            return False

    def _params(self, config: Config) -> None:
        from mlflow.entities import Param

        params = [Param(key, value) for key, value in config_params(config).items()]
        for first in range(0, len(params), 100):  # MLflow's most params of one call
            self.client.log_batch(self.run_id, params=params[first : first + 100])

    def _metrics(self, rounds: Sequence[dict], have: dict[str, set[int]] | None = None) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        batch = [
            Metric(key, value, now, metrics["round"])
            for metrics in rounds
            for key, value in numeric_fields(metrics).items()
            if metrics["round"] not in (have or {}).get(key, ())
        ]
        for first in range(0, len(batch), 1000):  # MLflow's most metrics of one call
            self.client.log_batch(self.run_id, metrics=batch[first : first + 1000])

    def round(self, metrics: dict) -> None:
        self._metrics([metrics])

    def finish(self, summary: dict, run_dir: Path) -> None:
        for name in self.ARTIFACTS:
            if (run_dir / name).is_file():
                self.client.log_artifact(self.run_id, str(run_dir / name))
        if self.plot is not None:
            try:
                with tempfile.TemporaryDirectory() as scratch:
                    png = Path(scratch) / "plot.png"
                    self.plot(run_dir, png)
                    self.client.log_artifact(self.run_id, str(png))
            except Exception as exc:  # noqa: BLE001 - the run's numbers are logged; a figure is not worth them
                log.warning("tracking: %s: the plot artifact was not logged: %s", self.label, _first_line(exc))
        if summary.get("algorithm"):
            self.client.set_tag(self.run_id, "algorithm", summary["algorithm"])  # a plug-in's name, not its path
        status = summary.get("status", "complete")
        self.client.set_tag(self.run_id, "status", status)
        self.client.set_terminated(self.run_id, "FINISHED" if status in ("complete", "degraded") else "FAILED")

    def stop(self, status: str, failed: bool) -> None:
        self.client.set_tag(self.run_id, "status", status)
        self.client.set_terminated(self.run_id, "FAILED" if failed else "KILLED")


class Tracker:
    """The run's tracking stores. They are opened before round 1; then a thread of their own writes each round and
    the end, so a store costs the round loop a queue put, and a slow one never stalls a round. A store that fails is
    warned about once and dropped: the run goes on, metrics.jsonl keeps every round, and ``--resume`` writes what
    the store missed."""

    def __init__(self, sinks: Sequence[Sink] = ()) -> None:
        self.sinks = list(sinks)
        self._queue: queue.SimpleQueue[tuple[str, str, tuple]] | None = None
        self._writer: threading.Thread | None = None

    def start(self, config: Config, run_dir: Path, previous: Sequence[dict]) -> None:
        stored = _read_state(run_dir) if self.sinks else {}
        state = {}
        for sink in list(self.sinks):
            part = self._call(sink, "start", "start", config, run_dir, previous, stored.get(sink.name, {}))
            if part is not None:
                state[sink.name] = part
        if state:
            try:
                _write_state(run_dir, state)
            except OSError as exc:
                log.warning("tracking: %s not written (%s): a --resume starts new tracking runs", STATE, exc)
        if self.sinks:
            self._queue = queue.SimpleQueue()
            self._writer = threading.Thread(target=self._write, args=(self._queue,), name="cvfl-tracking", daemon=True)
            self._writer.start()

    def round(self, metrics: dict) -> None:
        if self._queue is not None:
            self._queue.put((f"round {metrics.get('round')}", "round", (dict(metrics),)))

    def finish(self, summary: dict, run_dir: Path) -> None:
        """Write the end: the rounds still queued first, then each store's summary and artifacts; return after."""
        self._last(("the end", "finish", (dict(summary), run_dir)))

    def stop(self, error: BaseException) -> None:
        """The run stopped before its end by ``error``: an Exception is ``failed``, Ctrl-C or SIGTERM ``stopped``."""
        failed = isinstance(error, Exception)
        self._last(("the stop", "stop", ("failed" if failed else "stopped", failed)))

    def _last(self, item: tuple[str, str, tuple]) -> None:
        if self._queue is None or self._writer is None:
            return
        self._queue.put(item)
        self._queue.put(("", "", ()))  # the end of the queue
        self._writer.join()
        self._queue = self._writer = None

    def _write(self, items: queue.SimpleQueue[tuple[str, str, tuple]]) -> None:
        while True:
            what, method, args = items.get()
            if not method:
                return
            for sink in list(self.sinks):
                self._call(sink, what, method, *args)

    def _call(self, sink: Sink, what: str, method: str, *args: Any) -> Any:
        try:
            return getattr(sink, method)(*args)
        except Exception as exc:  # noqa: BLE001 - a store must never stop the run; it is dropped, and said so
            self.sinks.remove(sink)
            log.warning(
                "tracking: %s failed at %s and is no longer written: %s; the run goes on (metrics.jsonl has every "
                "round; --resume writes what the store missed)",
                sink.label,
                what,
                _first_line(exc),
            )
            return None


def _read_state(run_dir: Path) -> dict:
    with suppress(OSError, ValueError):
        state = json.loads((run_dir / STATE).read_text())
        if isinstance(state, dict):
            return {k: v for k, v in state.items() if isinstance(v, dict)}
    return {}


def _write_state(run_dir: Path, state: dict) -> None:
    handle, temporary = tempfile.mkstemp(prefix=f".{STATE}-", dir=run_dir)
    try:
        with os.fdopen(handle, "w") as file:
            file.write(json.dumps(state, indent=2) + "\n")
        os.chmod(temporary, 0o644)
        os.replace(temporary, run_dir / STATE)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def start_tracking(config: Config, run_dir: Path | None, previous: Sequence[dict], plot: Plot | None = None) -> Tracker:
    """Return the run's :class:`Tracker`, its stores started with the rounds so far (none asked for: no stores).

    Raises ConfigError if a store is asked for without its extra, or without an output directory (a store holds
    a copy of the run's metrics.jsonl); a store that fails to start is warned about and dropped.
    """
    tracking = config.tracking
    if not (tracking.tensorboard or tracking.mlflow):
        return Tracker()
    _require(config)
    if run_dir is None:
        raise ConfigError("tracking.tensorboard and tracking.mlflow need the run's output directory (--out)")
    sinks: list[Sink] = []
    if tracking.tensorboard:
        sinks.append(TensorBoardSink(tracking.tensorboard))
    if tracking.mlflow:
        sinks.append(MlflowSink(tracking.mlflow, tracking.mlflow_experiment, plot))
    tracker = Tracker(sinks)
    tracker.start(config, run_dir, previous)
    return tracker
