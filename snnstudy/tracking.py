"""MLflow records: one run per training run, params from the resolved config, metrics per epoch,
the trained network as an MLflow model, and the summary that tells where to find it all."""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import shlex
import tempfile
import time
import traceback
from collections.abc import Mapping, Sequence
from pathlib import Path

import mlflow
from mlflow.entities import Metric, Param, RunStatus, RunTag
from mlflow.tracking import MlflowClient

from snnstudy.cbuild import cpu_model
from snnstudy.errors import StopError, first_line
from snnstudy.records import (
    ARM_TAG,
    CHECKPOINT_ARTIFACT,
    COMMAND_TAG,
    COMMIT_TAG,
    ERROR_TAG,
    EXPERIMENT_KIND_TAG,
    EXPERIMENT_KIND_TRAINING,
    KIND_TAG,
    LATENCY_EVENT_MS,
    LATENCY_SAMPLE_MS,
    MACHINE_TAG,
    MODEL_ARTIFACT,
    PARENT_TAG,
    PROCESS_TAG,
    PRUNED_TAG,
    STATE_TAG,
    TEST_ACCURACY,
    VAL_ACCURACY,
    VIEW_NAME,
    VIEW_TAG,
)
from snnstudy.redact import redact

__all__ = ["ARM_TAG", "KIND_TAG", "STATE_TAG", "redact"]

log = logging.getLogger(__name__)
# MLflow's SQL store logs every database error with its full traceback before raising it; the
# error reaches us, and a store fault ends the command with one line naming the store.
logging.getLogger("mlflow.store.db.utils").setLevel(logging.CRITICAL)


class TrackingError(StopError, RuntimeError):
    """The tracking store cannot be reached or created; the message names the (redacted) URI."""


class StoppedEarly(Exception):  # noqa: N818 - a state, not an error
    """Raised to stop a run on purpose (a pruner did): recorded as pruned, not failed."""


def provenance() -> dict[str, str]:
    """Tags that say what produced a record: the code's commit, the machine, the command."""
    import platform
    import subprocess
    import sys

    import torch

    here = Path(__file__).resolve().parent
    commit = "unknown"
    try:
        rev = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10)
        if rev.returncode == 0:
            commit = rev.stdout.strip()
            dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=10).stdout.strip()
            commit += "-dirty" if dirty else ""
    except (OSError, subprocess.SubprocessError):
        pass
    cpu = cpu_model()
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
    return {
        COMMIT_TAG: commit,
        MACHINE_TAG: f"{platform.node()}: {os.cpu_count()} x {cpu}, GPU {gpu}, "
                            f"Python {platform.python_version()}, torch {torch.__version__}",
        COMMAND_TAG: redact(" ".join(["python -m snnstudy", *sys.argv[1:]]))[:5000],
    }


def flatten(d: Mapping, prefix: str = "") -> dict[str, str]:
    """Dotted keys of a nested mapping (passwords in URLs masked); lists become strings."""
    out: dict[str, str] = {}
    for k, v in d.items():
        key = f"{prefix}{str(k).lstrip('+~')}"
        if isinstance(v, Mapping):
            out.update(flatten(v, key + "."))
        else:
            out[key] = redact(str(v))
    return out


def log_params(c: MlflowClient, run_id: str, params: Mapping[str, str]) -> None:
    items = [Param(k, redact(v)[:6000]) for k, v in params.items()]
    for i in range(0, len(items), 100):  # MLflow takes at most 100 params per batch
        c.log_batch(run_id, params=items[i : i + 100])


# --- first use of a store, safe when several processes start at once ---------------------------
@contextlib.contextmanager
def file_lock(path: str | Path):
    """Hold an exclusive advisory lock (``fcntl.flock``) on ``path`` (created if missing).

    Serialises processes of one machine around a one-time step, such as creating a database
    schema; it is released when the block ends or the process dies.
    """
    import fcntl

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def lock_path(uri: str) -> Path:
    """The lock file of a store: beside a sqlite database file, else one per URI in the temp dir."""
    if uri.startswith("sqlite:///"):
        db = Path(uri[len("sqlite:///"):].split("?", 1)[0])
        if str(db) and db.parent.is_dir():
            return db.with_name(db.name + ".lock")
    digest = hashlib.sha256(uri.encode()).hexdigest()[:16]
    return Path(tempfile.gettempdir()) / f"snnstudy-mlflow-{digest}.lock"


# Errors of two processes creating one fresh schema at once (tables, alembic's version row).
_RACE_TEXTS = ("already exists", "duplicate column", "online migration", "database is locked", "unique constraint")
_READY: set[str] = set()  # stores this process has opened under the lock


def with_retry(what, attempts: int = 4):
    """``what()``, retried on the transient errors of a store another process writes at the same time."""
    for attempt in range(attempts):
        try:
            return what()
        except Exception as exc:
            if attempt == attempts - 1 or not any(t in str(exc).lower() for t in _RACE_TEXTS):
                raise
            time.sleep(0.2 * (attempt + 1))
    raise AssertionError("unreachable")


def locked_first_use(uri: str) -> None:
    """Open the store at ``uri`` (creating its schema if it is new) under ``file_lock``, retrying
    the errors of a concurrent creation; once per process and store."""
    if uri in _READY:
        return
    with file_lock(lock_path(uri)), _few_retries():
        try:
            with_retry(lambda: MlflowClient(tracking_uri=uri).search_experiments(max_results=1))
        except Exception as exc:
            raise TrackingError(f"tracking.uri={redact(uri)}: cannot open the MLflow store: "
                                f"{store_error_text(exc)}"[:2000]) from None
    _READY.add(uri)


#: Database drivers by module name: what to install when SQLAlchemy cannot import one.
DRIVERS = {"psycopg": "psycopg[binary]", "psycopg2": "psycopg2-binary", "pymysql": "pymysql"}


def store_error_text(exc: BaseException) -> str:
    """A store's error as one redacted line, with the package to install for a missing driver."""
    root = exc
    while root.__cause__ is not None or root.__context__ is not None:
        if isinstance(root, ImportError):
            break
        root = root.__cause__ or root.__context__
    if isinstance(root, ImportError) and root.name:
        package = DRIVERS.get(root.name.split(".")[0], root.name)
        return f"no database driver {root.name!r}: pip install '{package}'"
    return redact(first_line(exc) or type(exc).__name__)


#: The first request to a store: MLflow's defaults (7 HTTP retries with backoff factor 2; 10
#: database connection attempts) take minutes to report a store that is not there. Later requests
#: keep MLflow's (or the user's) values.
FIRST_USE_HTTP = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "2", "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "1",
                  "MLFLOW_HTTP_REQUEST_TIMEOUT": "20"}
FIRST_USE_DB_ATTEMPTS = 4


@contextlib.contextmanager
def _few_retries():
    import mlflow.store.db.utils as db_utils

    saved = {k: os.environ.get(k) for k in FIRST_USE_HTTP}
    os.environ.update({k: v for k, v in FIRST_USE_HTTP.items() if saved[k] is None})
    attempts = getattr(db_utils, "MAX_RETRY_COUNT", None)
    if attempts is not None:
        db_utils.MAX_RETRY_COUNT = min(attempts, FIRST_USE_DB_ATTEMPTS)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
        if attempts is not None:
            db_utils.MAX_RETRY_COUNT = attempts


def client(uri: str) -> MlflowClient:
    """A client of the store at ``uri``, opened safely on first use (see ``locked_first_use``)."""
    from snnstudy.progress import interactive

    if not interactive():  # MLflow's own artifact download bars, in a log file
        os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    mlflow.set_tracking_uri(uri)
    locked_first_use(uri)
    return MlflowClient(tracking_uri=uri)


def child_filter(parent_id: str, status: str | None = "FINISHED", tags: Mapping[str, str] | None = None) -> str:
    """The MLflow search filter for the runs of one parent run: of ``status`` (None: any) and
    with these tag values. The one place that query is written."""
    parts = [f"tags.`{PARENT_TAG}` = '{parent_id}'"]
    parts += [f"tags.`{k}` = '{v}'" for k, v in (tags or {}).items()]
    if status is not None:
        parts.append(f"attributes.status = '{status}'")
    return " and ".join(parts)


def child_runs(c: MlflowClient, experiment_ids: Sequence[str], parent_id: str, status: str | None = "FINISHED",
               tags: Mapping[str, str] | None = None, order: str = "ASC") -> list:
    """The runs of one parent run (see :func:`child_filter`), oldest first unless ``order="DESC"``."""
    return c.search_runs(list(experiment_ids), child_filter(parent_id, status, tags),
                         order_by=[f"attributes.start_time {order}"], max_results=5000)


def experiment_id(c: MlflowClient, name: str, artifact_root: str | None) -> str:
    """The id of experiment ``name``, created (under the store's lock) if missing; both new and
    older experiments are marked as model training, which MLflow 3's UI opens on the runs."""
    with file_lock(lock_path(c.tracking_uri)):
        exp = c.get_experiment_by_name(name)
        if exp is None:
            location = None
            if artifact_root:
                location = Path(artifact_root).expanduser().resolve().as_uri()
            try:
                return c.create_experiment(name, artifact_location=location,
                                           tags={EXPERIMENT_KIND_TAG: EXPERIMENT_KIND_TRAINING, VIEW_TAG: runs_view()})
            except mlflow.exceptions.MlflowException:  # created by a process not using the lock
                exp = c.get_experiment_by_name(name)
        if EXPERIMENT_KIND_TAG not in exp.tags:
            c.set_experiment_tag(exp.experiment_id, EXPERIMENT_KIND_TAG, EXPERIMENT_KIND_TRAINING)
        if exp.tags.get(VIEW_TAG) != runs_view():
            c.set_experiment_tag(exp.experiment_id, VIEW_TAG, runs_view())
        return exp.experiment_id


def runs_view() -> str:
    """The runs table of the printed links: accuracy and event-engine latency as columns, the
    newest run first (column ids as the MLflow UI writes them: ``metrics.`NAME```)."""
    import json

    columns = [f"metrics.`{m}`" for m in (VAL_ACCURACY, TEST_ACCURACY, LATENCY_EVENT_MS, LATENCY_SAMPLE_MS)]
    return json.dumps({"selectedColumns": columns, "columnOrder": columns, "orderByKey": "attributes.start_time",
                       "orderByAsc": False}, separators=(",", ":"))


def process_label(pid: int | None = None) -> str:
    """host:pid, the writer of a run or trial (a study's workers are processes on one host)."""
    return f"{os.uname().nodename}:{pid or os.getpid()}"


def _gone(label: str, stopped: set[str]) -> bool:
    host, _, pid = label.rpartition(":")
    if label in stopped:
        return True
    if host != os.uname().nodename or not pid.isdigit():
        return False  # another machine's worker: its heartbeat decides
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except OSError:
        return False
    return False


def end_abandoned_runs(c: MlflowClient, parent_run_id: str, stopped: set[str], why: str) -> list[str]:
    """End as KILLED the child runs of ``parent_run_id`` still RUNNING although the process that
    wrote them has stopped (one of ``stopped``, or dead on this host). A stop request can land
    where no clean-up of the run itself can follow: inside its creation, or inside its own
    clean-up. Returns the ended run ids."""
    exp = c.get_run(parent_run_id).info.experiment_id
    ended = []
    for r in child_runs(c, [exp], parent_run_id, status="RUNNING"):
        label = r.data.tags.get(PROCESS_TAG)
        if label is None or not _gone(label, stopped):
            continue
        end_killed(c, r.info.run_id, why)
        ended.append(r.info.run_id)
    return ended


def end_killed(c: MlflowClient, run_id: str, why: str) -> None:
    """End a run whose process can no longer end it: state failed, the reason, status KILLED."""
    with_retry(lambda: c.set_tag(run_id, STATE_TAG, "failed"))
    with_retry(lambda: c.set_tag(run_id, ERROR_TAG, why))
    with_retry(lambda: c.set_terminated(run_id, "KILLED"))


class Run:
    """A context manager around one MLflow run, ended FAILED with the error text on exceptions.

    Every text it writes (params, tags, texts, the error) is redacted first.
    """

    def __init__(self, tracking: Mapping, tags: Mapping[str, str], params: Mapping[str, str],
                 run_name: str | None = None, parent_run_id: str | None = None):
        self.uri = tracking["uri"]
        self.client = client(self.uri)
        self.experiment_id = experiment_id(self.client, tracking["experiment"], tracking.get("artifact_root"))
        all_tags = {k: redact(v) for k, v in tags.items()} | {PROCESS_TAG: process_label()}
        if parent_run_id:
            all_tags[PARENT_TAG] = parent_run_id
        run = self.client.create_run(self.experiment_id, run_name=redact(run_name) if run_name else None,
                                     tags=all_tags)
        self.run_id = run.info.run_id
        self.run_name = run.info.run_name
        self.model_id: str | None = None  # the logged model, once there is one (its page lists its figures)
        try:  # a stop request or error before __enter__ must not leave the new run RUNNING
            log_params(self.client, self.run_id, params)
        except BaseException as exc:
            with contextlib.suppress(Exception):
                self.__exit__(type(exc), exc, exc.__traceback__)
            raise

    def __enter__(self) -> Run:
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc is None:
            self.client.set_tag(self.run_id, STATE_TAG, "complete")
            self.client.set_terminated(self.run_id, RunStatus.to_string(RunStatus.FINISHED))
            return False
        if isinstance(exc, StoppedEarly):
            self.client.set_tag(self.run_id, STATE_TAG, "pruned")
            self.client.set_tag(self.run_id, PRUNED_TAG, redact(str(exc))[:5000])
            self.client.set_terminated(self.run_id, "KILLED")
            return False
        text = "".join(traceback.format_exception_only(exc_type, exc)).strip()
        self.client.set_tag(self.run_id, STATE_TAG, "failed")
        self.client.set_tag(self.run_id, ERROR_TAG, redact(text)[:5000])
        self.client.set_terminated(self.run_id, "KILLED" if isinstance(exc, KeyboardInterrupt) else "FAILED")
        return False

    def log_metrics(self, metrics: Mapping[str, float], step: int = 0, of_model: bool = False) -> None:
        """Log ``metrics`` at ``step``: the epoch for curves, MLflow's default 0 for a figure
        measured once (the UI shows those as values, not as one point of a curve). ``of_model``:
        they describe the logged model too, and its page lists them."""
        now = int(time.time() * 1000)
        model_id = self.model_id if of_model else None
        self.client.log_batch(
            self.run_id, metrics=[Metric(k, float(v), now, step, model_id=model_id) for k, v in metrics.items()]
        )

    def set_tags(self, tags: Mapping[str, str]) -> None:
        self.client.log_batch(self.run_id, tags=[RunTag(k, redact(v)) for k, v in tags.items()])

    def log_figure(self, fig, name: str) -> None:
        import matplotlib.pyplot as plt

        self.client.log_figure(self.run_id, fig, name)
        plt.close(fig)

    def log_artifact(self, path: str | Path) -> None:
        self.client.log_artifact(self.run_id, str(path))

    def log_text(self, text: str, name: str) -> None:
        self.client.log_text(self.run_id, redact(text), name)

    def log_model(self, model, inputs: Sequence, params: Mapping[str, str] = ()) -> str:
        """Log ``model`` as this run's MLflow model (see ``log_model``) with ``params`` on its page;
        returns its model id."""
        self.model_id = log_model(self.client, self.experiment_id, self.run_id, model, inputs)
        if params:
            self.client.log_model_params(self.model_id, {k: redact(str(v))[:6000] for k, v in params.items()})
        return self.model_id


# --- the MLflow model --------------------------------------------------------------------------
# Time steps kept in a model's input example: its JSON (and MLflow's indented serving copy) is
# ~0.7 MB per step at 2x128x128; the signature leaves the time axis free.
EXAMPLE_STEPS = 4


def example_window(inputs: Sequence, steps: int = EXAMPLE_STEPS) -> list:
    """``inputs`` (one sample each, (C, H, W, T) or batched) cut to ``steps`` time steps from the
    first step where any input spikes, so the example is small but shows activity."""
    import torch

    xs = [torch.as_tensor(x) for x in inputs]
    active = torch.zeros(xs[0].shape[-1], dtype=torch.bool)
    for x in xs:
        active |= (x.reshape(-1, x.shape[-1]) != 0).any(dim=0)
    start = int(active.nonzero()[0]) if bool(active.any()) else 0
    start = max(0, min(start, xs[0].shape[-1] - steps))
    return [x[..., start : start + steps].contiguous() for x in xs]


class _DropPickleWarning(logging.Filter):
    """MLflow warns that a pickled model can run code on load; ``snnstudy.model_pickle`` loads
    nothing but network classes and tensors, so the warning would only mislead."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "Pickle" not in record.getMessage()


def log_model(c: MlflowClient, experiment: str, run_id: str, model, inputs: Sequence) -> str:
    """Log ``model`` as run ``run_id``'s MLflow model ``model``, loadable in a fresh process with
    ``mlflow.pytorch.load_model("runs:/<run id>/model")`` wherever snnstudy imports.

    ``inputs``: one sample per network input, (C, H, W, T) spike counts; their ``example_window``
    (batch 1) is the input example, and the signature takes uint8 (N, C, H, W, T) with N and T
    free and gives float spikes (N, classes, T). The fusion network is logged behind one input
    (``PackedInputs``: both streams flattened and concatenated, ``PackedInputs.pack``), since
    MLflow's PyTorch pyfunc ``predict`` takes a single array.
    """
    import copy

    import numpy as np
    import torch
    from mlflow.models.signature import ModelSignature
    from mlflow.types.schema import Schema, TensorSpec

    from snnstudy import model_pickle

    net = model
    if any(p.device.type != "cpu" for p in model.parameters()):
        net = copy.deepcopy(model).cpu()
    net.eval()
    xs = [x[None].to(torch.uint8) for x in example_window(inputs)]
    if len(xs) > 1:
        from snnstudy.model.network import PackedInputs

        net, xs = PackedInputs(net), [PackedInputs.pack(*xs)]
    with torch.inference_mode():
        out = net(*xs)
    signature = ModelSignature(inputs=Schema([TensorSpec(np.dtype(np.uint8), (-1, *xs[0].shape[1:-1], -1))]),
                               outputs=Schema([TensorSpec(np.dtype(np.float32), (-1, out.shape[1], -1))]))
    example = xs[0].numpy()
    logged = c.create_logged_model(experiment, name=MODEL_ARTIFACT, source_run_id=run_id)
    quiet = _DropPickleWarning()
    pt_log = logging.getLogger("mlflow.pytorch")
    pt_log.addFilter(quiet)
    try:
        mlflow.pytorch.log_model(
            net, name=MODEL_ARTIFACT, run_id=run_id, model_id=logged.model_id, signature=signature,
            input_example=example, serialization_format="pickle", pickle_module=model_pickle,
            pip_requirements=[f"torch=={torch.__version__.split('+')[0]}", f"numpy=={np.__version__}",
                              f"mlflow=={mlflow.__version__}"])
    finally:
        pt_log.removeFilter(quiet)
    return logged.model_id


def register_model(uri: str, run_id: str, name: str) -> str:
    """Register run ``run_id``'s MLflow model as a new version of registered model ``name``
    (created if new); returns the version. For ``sweep.register_model=NAME``."""
    c = client(uri)
    try:
        run = c.get_run(run_id)
    except mlflow.exceptions.MlflowException as exc:
        raise ValueError(f"register_model: no run {run_id!r} at {redact(uri)}") from exc
    models = c.search_logged_models([run.info.experiment_id],
                                    filter_string=f"source_run_id = '{run_id}' AND name = '{MODEL_ARTIFACT}'")
    if not models:
        raise ValueError(f"register_model: run {run_id} has no MLflow model (it was trained with "
                         f"tracking.log_model=false, or before runs logged one)")
    if not _registered(c, name):
        c.create_registered_model(name)
    version = c.create_model_version(name, source=models[0].model_uri, run_id=run_id, model_id=models[0].model_id)
    return str(version.version)


def _registered(c: MlflowClient, name: str) -> bool:
    try:
        c.get_registered_model(name)
    except mlflow.exceptions.MlflowException:
        return False
    return True


# --- run names and the closing summary ---------------------------------------------------------
NAME_SEP = " · "
# Overrides a run name leaves out: the arm and data it names anyway, and where records go.
_UNNAMED = ("arm", "data", "cache_dir")
_UNNAMED_PREFIXES = ("tracking.", "hydra.")


def run_name(arm: str, data: str, overrides: Sequence[str] = (), limit: int = 120) -> str:
    """What sets this run apart, e.g. ``event · synthetic · train.lr=0.02 debug=smoke``: the arm,
    the data, and the command-line overrides (passwords masked, at most ``limit`` characters)."""
    shown = []
    for o in overrides:
        key = o.split("=", 1)[0].lstrip("+")
        if key.lstrip("~") in _UNNAMED or key.lstrip("~").startswith(_UNNAMED_PREFIXES):
            continue
        key, eq, value = o.lstrip("+").partition("=")
        if len(value) >= 2 and value[0] == value[-1] and value[0] in "'\"":
            value = value[1:-1]  # the shell-safe quotes of the command line
        text = redact(key + eq + value)
        shown.append(text if len(text) <= 40 else text[:39] + "…")
    name = NAME_SEP.join([arm, data])
    for i, text in enumerate(shown):
        more = f" (+{len(shown) - i - 1} more)" if i < len(shown) - 1 else ""
        sep = NAME_SEP if i == 0 else " "
        if len(name) + len(sep) + len(text) + len(more) > limit:
            return name + f"{' ' if i else NAME_SEP}(+{len(shown) - i} more)"
        name += sep + text
    return name


def trial_run_name(study: str, number: int) -> str:
    """A study trial's run name, e.g. ``depth_encoding #7``."""
    return f"{study} #{number}"


def ui_command(uri: str) -> str:
    """The command that shows the records at ``uri`` (passwords masked)."""
    if uri.startswith(("http://", "https://")):
        return f"open {redact(uri)} in a browser (a tracking server)"
    return "mlflow ui --backend-store-uri " + shlex.quote(redact(uri))


#: MLflow 3's UI opens in its GenAI mode unless the link asks for model training.
_ML_VIEW = "workflowType=machine_learning"


def _ui_base(uri: str) -> str:
    return (redact(uri) if uri.startswith(("http://", "https://")) else "http://127.0.0.1:5000").rstrip("/")


def run_url(uri: str, experiment: str, run_id: str) -> str:
    """The run's page (Model-training view), on the tracking server or ``mlflow ui``'s default address."""
    return f"{_ui_base(uri)}/#/experiments/{experiment}/runs/{run_id}?{_ML_VIEW}"


def experiment_url(uri: str, experiment: str) -> str:
    """The experiment's runs table with accuracy and latency columns (the saved view ``VIEW_NAME``)."""
    return f"{_ui_base(uri)}/#/experiments/{experiment}/runs?viewStateShareKey={VIEW_NAME}&{_ML_VIEW}"


def summary_lines(title: str, figures: Sequence[str], output_dir: str | Path | None, run_id: str,
                  uri: str, experiment: str | None = None) -> list[str]:
    """The lines a command ends with: ``title``, its ``figures``, the output folder, the MLflow
    run, and how to see it. Reusable for studies and pipelines (the parent run)."""
    lines = [title, *(f"  {f}" for f in figures)]
    if output_dir is not None:
        lines.append(f"  outputs:    {Path(output_dir).resolve()}")
    lines.append(f"  MLflow run: {run_id}" + (f" (experiment {experiment})" if experiment else ""))
    lines.append(f"  view:       {ui_command(uri)}")
    if experiment:
        lines.append(f"              then {run_url(uri, experiment, run_id)}")
        lines.append(f"              all runs: {experiment_url(uri, experiment)}")
    return [redact(line) for line in lines]


def resolve_checkpoint(spec: str, arm: str, tracking: Mapping) -> tuple[Path, str]:
    """(checkpoint path, source) from a file path, an MLflow run id, or "latest" (the newest
    finished run of ``arm``); source is the run id, or the path for a plain file."""
    spec = str(spec)
    if os.path.exists(os.path.expanduser(spec)):
        return Path(spec).expanduser(), spec
    c = client(tracking["uri"])
    if spec == "latest":
        exp = c.get_experiment_by_name(tracking["experiment"])
        runs = [] if exp is None else c.search_runs(
            [exp.experiment_id],
            filter_string=f"tags.`{ARM_TAG}` = '{arm}' and tags.`{KIND_TAG}` = 'run' "
                          "and attributes.status = 'FINISHED'",
            order_by=["attributes.start_time DESC"],
            max_results=1,
        )
        if not runs:
            raise ValueError(
                f"arm.init.{arm}=latest: no finished {arm} run in experiment "
                f"{tracking['experiment']!r} at {tracking['uri']}; train one first (arm={arm})"
            )
        spec = runs[0].info.run_id
    try:
        c.get_run(spec)
    except mlflow.exceptions.MlflowException as exc:
        raise ValueError(
            f"arm.init.{arm}={spec!r} is neither an existing file nor an MLflow run id at {tracking['uri']}"
        ) from exc
    dest = tempfile.mkdtemp(prefix=f"snnstudy-{arm}-")
    try:
        path = mlflow.artifacts.download_artifacts(run_id=spec, artifact_path=CHECKPOINT_ARTIFACT, dst_path=dest,
                                                   tracking_uri=tracking["uri"])
    except Exception as exc:
        raise ValueError(f"arm.init.{arm}: run {spec} has no model.pt artifact ({exc})") from exc
    return Path(path), spec
