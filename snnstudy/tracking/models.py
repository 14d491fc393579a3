"""The trained network as an MLflow model: its small input example, its signature, logging it
(loadable wherever snnstudy imports) and registering it as a model version."""

from __future__ import annotations

import logging
from collections.abc import Sequence

import mlflow
from mlflow.tracking import MlflowClient

from snnstudy.records import MODEL_ARTIFACT
from snnstudy.redact import redact

from .store import client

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
