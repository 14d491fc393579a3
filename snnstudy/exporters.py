"""The formats a trained network is written in, one exporter each (the MLflow model, Lava netx,
NIR). Each declares what it can hold: ``unsupported(model)`` says why not, or None, so a run
writes every format that fits its network and names the ones that do not."""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path

from snnstudy import records
from snnstudy.registry import Registry

log = logging.getLogger(__name__)


@dataclass
class ExportContext:
    """What an exporter may need besides the network: where files go, the run's time step, sample
    inputs (for the MLflow model's signature) and the params its page shows."""

    out: Path
    dt_s: float
    sample_inputs: tuple = ()
    page_params: dict = field(default_factory=dict)


class Exporter(ABC):
    @abstractmethod
    def unsupported(self, model) -> str | None:
        """Why this format cannot hold ``model``; None when it can."""

    @abstractmethod
    def write(self, rec, model, ctx: ExportContext) -> None:
        """Write ``model`` and log it to the run ``rec``."""


EXPORTERS: Registry[type[Exporter]] = Registry("exporter", "exporter")


@EXPORTERS.register("mlflow")
class MlflowModel(Exporter):
    """The MLflow model (safe-pickled torch network, signature, the model page's params)."""

    def unsupported(self, model) -> str | None:
        return None

    def write(self, rec, model, ctx):
        rec.log_model(model, ctx.sample_inputs, ctx.page_params)


@EXPORTERS.register("netx")
class Netx(Exporter):
    """Lava's netx HDF5: one input stream of CUBA neurons (so not the fusion network)."""

    def unsupported(self, model) -> str | None:
        from snnstudy.model import netx

        return None if netx.exportable(model) else ("netx holds a single-input network of CUBA LIF neurons "
                                                    "(not the fusion network, nor another neuron model)")

    def write(self, rec, model, ctx):
        from snnstudy.model import netx

        rec.log_artifact(netx.export(model, ctx.out / records.NETX_ARTIFACT))


@EXPORTERS.register("nir")
class Nir(Exporter):
    """NIR at the run's time step: every arm, the fusion network as one graph with two inputs."""

    def unsupported(self, model) -> str | None:
        from snnstudy import nir

        return nir.unsupported(model)  # e.g. a decay of 0: an infinite time constant

    def write(self, rec, model, ctx):
        from snnstudy import nir

        rec.log_artifact(nir.export(model, ctx.out / records.NIR_ARTIFACT, dt=ctx.dt_s))


def export_all(rec, model, ctx: ExportContext) -> dict[str, str]:
    """Every registered format that can hold ``model``, written and logged; returns the ones left
    out, with why."""
    left_out = {}
    for name in EXPORTERS:
        exporter = EXPORTERS.get(name)()
        why = exporter.unsupported(model)
        if why is None:
            exporter.write(rec, model, ctx)
        else:
            left_out[name] = why
            log.info("no %s export: %s", name, why)
    return left_out
