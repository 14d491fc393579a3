"""snnstudy: experiment orchestration and studies for spiking CNNs on event, depth and fused data."""

from pathlib import Path

__version__ = "0.1.0"


def _find_conf() -> Path:
    """Hydra's config root: inside the package once installed, conf/ beside it in a checkout."""
    here = Path(__file__).resolve().parent
    for candidate in (here / "conf", here.parent / "conf"):
        if (candidate / "config.yaml").is_file():
            return candidate
    raise RuntimeError(f"snnstudy: no conf/config.yaml found beside or inside {here}; reinstall the package")


CONF_DIR = _find_conf()

# The group schemas that conf/'s yaml files name in their defaults lists (/TrainSchema@_here_, ...): in
# Hydra's ConfigStore before anything composes, whichever way it does (CLI, compose API, tests).
from snnstudy import schema as _schema  # noqa: E402

_schema.register()
# the built-in plugins' configs (next to their code) store themselves when they register
from snnstudy import encoding as _encoding  # noqa: E402, F401
from snnstudy.model import neuron_models as _neuron_models  # noqa: E402, F401
