"""MLflow as an observer: parameters, metrics, curves and artifacts of every stage.

One MLflow experiment per stage family (``icil/train``, ...; MLflow's classic machine-learning
view), one parent run per DVC stage instance spanning its work, one child run per member (named
``n<N_traj>-r<repetition>``). A run links to the runs it used (an evaluate run to the train run
that wrote the model it evaluated: tags ``lineage.<name>.run_id`` and a link in its note) and
names its DVC stage and git commit. Nothing in the pipeline reads MLflow back. The default
store is ``sqlite:///<repository root>/mlflow.db``; ``MLFLOW_TRACKING_URI`` overrides it.
:class:`NullTracker` is the no-op used when tracking is off or in library use.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import socket
import subprocess
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from icil.atomic import process_alive

os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
# A tracking server that does not answer must cost seconds, not minutes of retries.
os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "1")
os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "10")


class Tracker(Protocol):
    def log_params(self, params: Mapping[str, Any]) -> None: ...
    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None: ...
    def log_artifact(self, path: Path, artifact_path: str | None = None) -> None: ...
    def log_tags(self, tags: Mapping[str, str]) -> None: ...
    def log_children(self, children: list["ChildRun"]) -> None: ...


class ChildRun:
    """One member's record: tags, params, final metrics and curves (metric -> (steps, values))."""

    def __init__(self, name: str, tags: Mapping[str, str], params: Mapping[str, Any],
                 metrics: Mapping[str, float], curves: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None):
        self.name = name
        self.tags = dict(tags)
        self.params = dict(params)
        self.metrics = dict(metrics)
        self.curves = dict(curves or {})


class NullTracker:
    """Tracks nothing."""

    def log_params(self, params: Mapping[str, Any]) -> None:
        pass

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        pass

    def log_artifact(self, path: Path, artifact_path: str | None = None) -> None:
        pass

    def log_tags(self, tags: Mapping[str, str]) -> None:
        pass

    def log_children(self, children: list[ChildRun]) -> None:
        pass


def training_children(name: Callable[[Any], str], tags: Mapping[str, str], members: list[Any], keys: tuple[str, ...],
                      history: Mapping[str, np.ndarray], iterations: np.ndarray, failed: np.ndarray) -> list[ChildRun]:
    """One child run per trained member: its ``keys`` attributes as tags and params, the final
    value and the curve of every ``history`` metric ([n_points, M]), and its failed flag [M]."""
    children = []
    for i, m in enumerate(members):
        own = {k: getattr(m, k) for k in keys}
        children.append(ChildRun(name(m), {**tags, **{k: str(v) for k, v in own.items()},
                                           "failed": str(bool(failed[i])).lower()}, own,
                                 {f"final_{k}": float(v[-1, i]) for k, v in history.items()},
                                 {k: (iterations, v[:, i]) for k, v in history.items()}))
    return children


def flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    """Nested dicts / dataclasses -> {"a.b.c": value}."""
    if dataclasses.is_dataclass(tree) and not isinstance(tree, type):
        tree = dataclasses.asdict(tree)
    if isinstance(tree, Mapping):
        out: dict[str, Any] = {}
        for k, v in tree.items():
            out.update(flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: tree}


def git_commit(root: Path) -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def file_digest(path: Path) -> str:
    """The sha256 of a file (hex): how a run names the model it wrote or read."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def default_tracking_uri(root: Path) -> str:
    return os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{(root / 'mlflow.db').resolve()}"


class MlflowTracker:
    """Logs into one active parent run; children are created with ``mlflow.parentRunId``."""

    def __init__(self, client: Any, run_id: str, experiment_id: str, base_tags: Mapping[str, str]):
        self.client = client
        self.run_id = run_id
        self.experiment_id = experiment_id
        self.base_tags = dict(base_tags)

    def log_params(self, params: Mapping[str, Any]) -> None:
        from mlflow.entities import Param

        items = [Param(k, str(v)[:6000]) for k, v in params.items()]
        for i in range(0, len(items), 100):
            self.client.log_batch(self.run_id, params=items[i:i + 100])

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        self._log_metrics(self.run_id, metrics, step)

    def _log_metrics(self, run_id: str, metrics: Mapping[str, float], step: int | None) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        items = [Metric(k, float(v), now, step or 0) for k, v in metrics.items() if np.isfinite(v)]
        for i in range(0, len(items), 1000):
            self.client.log_batch(run_id, metrics=items[i:i + 1000])

    def log_artifact(self, path: Path, artifact_path: str | None = None) -> None:
        self.client.log_artifact(self.run_id, str(path), artifact_path)

    def log_tags(self, tags: Mapping[str, str]) -> None:
        from mlflow.entities import RunTag

        self.client.log_batch(self.run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])

    def log_children(self, children: list[ChildRun]) -> None:
        from mlflow.entities import Metric, Param, RunTag

        for child in children:
            tags = {**self.base_tags, **child.tags, "mlflow.parentRunId": self.run_id,
                    "mlflow.runName": child.name}
            run = self.client.create_run(self.experiment_id, tags=tags)
            rid = run.info.run_id
            now = int(time.time() * 1000)
            metrics = [Metric(k, float(v), now, 0) for k, v in child.metrics.items() if np.isfinite(v)]
            for name, (steps, values) in child.curves.items():
                metrics += [Metric(name, float(v), now, int(s)) for s, v in zip(steps, values) if np.isfinite(v)]
            params = [Param(k, str(v)) for k, v in child.params.items()]
            for i in range(0, max(len(metrics), 1), 1000):
                self.client.log_batch(rid, metrics=metrics[i:i + 1000], params=params if i == 0 else [],
                                      tags=[RunTag(k, str(v)) for k, v in tags.items()] if i == 0 else [])
            status = "FAILED" if child.tags.get("failed") == "true" else "FINISHED"
            self.client.set_terminated(rid, status=status)


class _Guarded:
    """A tracker whose calls never fail the stage: the first error warns once (naming the store and
    ``tracking.enabled: false``) and turns tracking off for the rest of the stage."""

    def __init__(self, inner: Tracker, uri: str):
        self.inner: Tracker = inner
        self.uri = uri

    def _call(self, name: str, *args: Any, **kwargs: Any) -> None:
        try:
            getattr(self.inner, name)(*args, **kwargs)
        except Exception as err:  # MLflow raises many types (HTTP, SQL, file system); none may stop the science
            tracking_off(self.uri, err)
            self.inner = NullTracker()

    def log_params(self, params: Mapping[str, Any]) -> None:
        self._call("log_params", params)

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        self._call("log_metrics", metrics, step)

    def log_artifact(self, path: Path, artifact_path: str | None = None) -> None:
        self._call("log_artifact", path, artifact_path)

    def log_tags(self, tags: Mapping[str, str]) -> None:
        self._call("log_tags", tags)

    def log_children(self, children: list[ChildRun]) -> None:
        self._call("log_children", children)


def tracking_off(uri: str, err: BaseException) -> None:
    """Warn that this stage stops logging to ``uri`` (its outputs are unaffected)."""
    import warnings

    first = str(err).strip().splitlines()[0] if str(err).strip() else ""
    warnings.warn(f"icil: MLflow tracking at {uri} failed ({type(err).__name__}: {first[:300]}); this stage goes on "
                  "without tracking (its outputs are unaffected; tracking.enabled: false turns tracking off)",
                  stacklevel=3)


@dataclasses.dataclass(frozen=True)
class Link:
    """The newest run of experiment ``<prefix>/<family>`` whose tag ``key`` is ``value`` (e.g. the train
    run whose ``model.sha256`` is the digest of the model an evaluate stage reads)."""

    family: str
    key: str
    value: str


EXPERIMENT_KIND = {"mlflow.experimentKind": "custom_model_development"}
"""Opens the experiments in MLflow's classic machine-learning view (runs, metrics, charts)."""


PROCESS_TAGS: dict[str, str] = {}
"""Tags of every stage run this process opens, its children's too (see :func:`tag_this_process`)."""


def tag_this_process(tags: Mapping[str, str]) -> None:
    """Give every later stage run of this process ``tags`` (the Atari profile a stage runs under)."""
    PROCESS_TAGS.update(tags)


def stage_name(default: str) -> str:
    """DVC's name of the running stage (``DVC_STAGE``), else ``default`` (a stage script run by hand)."""
    return os.environ.get("DVC_STAGE") or default


@contextmanager
def stage_run(enabled: bool, root: Path, family: str, run_name: str, tags: Mapping[str, str],
              prefix: str = "icil", links: Mapping[str, Link] | None = None) -> Iterator[Tracker]:
    """A parent run for one stage instance (or a :class:`NullTracker` when disabled), open while the
    stage works, named after its DVC stage (``run_name`` when the script runs outside DVC: one script
    serves several stages, e.g. ``train@cartpole-bc`` and ``setup_train@native-cartpole-paper-bc``);
    ``links`` name the runs it builds on (tags ``lineage.<name>.run_id``). Tracking never fails the
    stage: a store that cannot be reached, read or written turns it off with one warning."""
    if not enabled:
        yield NullTracker()
        return
    uri = default_tracking_uri(root)
    try:
        client, run_id, experiment_id, base = _open_run(uri, root, family, run_name, tags, prefix)
        _link(client, run_id, prefix, links or {})
    except Exception as err:  # see _Guarded
        tracking_off(uri, err)
        yield NullTracker()
        return
    tracker = _Guarded(MlflowTracker(client, run_id, experiment_id, base), uri)
    try:
        yield tracker
    except BaseException:
        _terminate(tracker, client, run_id, "FAILED")
        raise
    _terminate(tracker, client, run_id, "FINISHED")


def _open_run(uri: str, root: Path, family: str, run_name: str, tags: Mapping[str, str],
              prefix: str) -> tuple[Any, str, str, dict[str, str]]:
    from mlflow.tracking import MlflowClient

    from icil.nn.device import stage_provenance

    client = MlflowClient(tracking_uri=uri)
    experiment_id = _experiment(client, f"{prefix}/{family}")
    base = {"git.commit": git_commit(root), "dvc.stage": os.environ.get("DVC_STAGE", "manual"),
            "dvc.exp": os.environ.get("DVC_EXP_NAME", "workspace"),
            **{f"run.{k}": v for k, v in stage_provenance().items()}, **PROCESS_TAGS, **tags}
    mark_dead_runs_killed(client, prefix)
    base.update({"run.host": socket.gethostname(), "run.pid": str(os.getpid())})  # children carry them too
    run = client.create_run(experiment_id, tags={**base, "mlflow.runName": stage_name(run_name)})
    return client, run.info.run_id, experiment_id, base


def _experiment(client: Any, name: str) -> str:
    """The id of experiment ``name`` (created if absent), in the classic machine-learning view."""
    exp = client.get_experiment_by_name(name)
    if exp is None:
        return client.create_experiment(name, tags=EXPERIMENT_KIND)
    for key, value in EXPERIMENT_KIND.items():
        if exp.tags.get(key) != value:
            client.set_experiment_tag(exp.experiment_id, key, value)
    return exp.experiment_id


def _link(client: Any, run_id: str, prefix: str, links: Mapping[str, Link]) -> None:
    """Tag ``run_id`` with each linked run's id and write links to them into its note."""
    lines = []
    for name, link in links.items():
        exp = client.get_experiment_by_name(f"{prefix}/{link.family}")
        found = [] if exp is None else client.search_runs(
            [exp.experiment_id], filter_string=f"tags.`{link.key}` = '{link.value}'",
            order_by=["attributes.start_time DESC"], max_results=1)
        if not found:
            client.set_tag(run_id, f"lineage.{name}.run_id", "not tracked")
            continue
        other = found[0].info
        client.set_tag(run_id, f"lineage.{name}.run_id", other.run_id)
        lines.append(f"- {name}: [{found[0].data.tags.get('mlflow.runName', other.run_id)}]"
                     f"(#/experiments/{other.experiment_id}/runs/{other.run_id})")
    if lines:
        client.set_tag(run_id, "mlflow.note.content", "Built on:\n" + "\n".join(lines))


def mark_dead_runs_killed(client: Any, prefix: str) -> None:
    """Runs of the project's experiments (``<prefix>/...``) still RUNNING whose stage process (on this
    host) is gone were killed: mark them so (MLflow's KILLED), parents and children alike, so that no
    run stays RUNNING forever."""
    host = socket.gethostname()
    experiments = [e.experiment_id for e in client.search_experiments(filter_string=f"name LIKE '{prefix}/%'")]
    if not experiments:
        return
    runs = client.search_runs(experiments, filter_string="attributes.status = 'RUNNING'", max_results=1000)
    for run in runs:
        tags = run.data.tags
        if tags.get("run.host") != host or not tags.get("run.pid", "").isdigit():
            continue
        if not process_alive(int(tags["run.pid"])):
            client.set_terminated(run.info.run_id, status="KILLED")


def _terminate(tracker: _Guarded, client: Any, run_id: str, status: str) -> None:
    if isinstance(tracker.inner, NullTracker):
        return
    try:
        client.set_terminated(run_id, status=status)
    except Exception as err:  # see _Guarded
        tracking_off(tracker.uri, err)
