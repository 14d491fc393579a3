"""``validate(cfg)``: every value of a composed config checked before any data loads or any record
is made, as one ``ConfigError`` naming the key, the value and what is allowed.

Above the schemas on purpose: the types live in ``schema`` (which the encoders and neuron models
import for their choices), while this check also asks those registries and the model's layer
sizes, so it sits above them and nothing below imports it.
"""

from __future__ import annotations

from collections.abc import Mapping

from snnstudy.errors import ConfigError
from snnstudy.schema import _device, _encoding, _no_unknown_keys, _topology, _train, check_range


def _arm_inputs(cfg: Mapping, encoders: Mapping) -> None:
    """The topology must leave every layer of the arm's networks a map of at least 1 x 1."""
    from snnstudy.arms import modalities
    from snnstudy.model.network import layer_sizes

    for m in modalities(str(cfg["arm"]["name"])):
        width, height = encoders[m].size
        try:
            layer_sizes((height, width), cfg["topology"])
        except ConfigError as exc:
            raise ConfigError(exc.key, exc.value, f"{exc.allowed} for the {m} input {width}x{height} "
                                                  f"(encoding.{m}.size)") from None



#: The root config's keys: its groups, what +sweep / +experiment / +debug add, the cache, free-form
#: ``notes`` (``+notes.operator=ana``: recorded as params, read by nothing), and Hydra's own
#: (present when a config is composed with it).
TOP_LEVEL = ("data", "encoding", "neuron", "topology", "arm", "train", "tracking", "cache_dir", "debug", "sweep",
             "pipeline", "notes", "hydra")


def validate(cfg: Mapping) -> None:
    """Check every value of a composed config that its types cannot; raise ``ConfigError`` naming
    the first bad key, its value and what is allowed. Cheap checks first; those that need a
    registry (encoders, neuron models, optimizers, schedules) or torch come last."""
    unknown = [k for k in cfg if k not in TOP_LEVEL]
    if unknown:  # a nested unknown key is refused by its schema; a top-level one would be ignored
        raise ConfigError(str(unknown[0]), cfg[unknown[0]], f"no such top-level key; the keys are {list(TOP_LEVEL)}")
    for group in ("train", "encoding", "neuron", "topology", "arm", "tracking", "debug"):
        if group in cfg:
            _no_unknown_keys(cfg[group], group)
    if "debug" in cfg and cfg["debug"] is not None and "epochs" in cfg["debug"]:
        check_range(cfg["debug"], "epochs", "debug", 1)
    _train(cfg["train"])
    _encoding(cfg["encoding"])
    _topology(cfg["topology"])

    from snnstudy.encoding import make_encoder

    encoders = {m: make_encoder(cfg["encoding"], m) for m in ("event", "depth")}
    _arm_inputs(cfg, encoders)

    from snnstudy.model.neuron_models import neuron_params
    from snnstudy.train import OPTIMIZERS, SCHEDULES

    neuron_params(cfg["neuron"])
    OPTIMIZERS.get(str(cfg["train"]["optimizer"]))
    SCHEDULES.get(str(cfg["train"]["schedule"]))
    _device(str(cfg["train"]["device"]))
