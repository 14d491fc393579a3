"""`python -m snnstudy`: compose conf/config.yaml with the command line and train one arm."""

import hydra
from omegaconf import DictConfig

from snnstudy import CONF_DIR


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def _app(cfg: DictConfig) -> float | None:
    from snnstudy.job import run  # heavy imports only once a job really runs (fast --help)

    return run(cfg)


def main() -> None:
    _app()


if __name__ == "__main__":
    main()
