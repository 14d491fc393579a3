"""`python -m snnstudy`: compose conf/config.yaml with the command line; train one arm, run a
study when a sweep is selected (`+sweep=NAME`), or a pipeline of arms (`+experiment=paper`)."""

import hydra
from omegaconf import DictConfig

from snnstudy import CONF_DIR


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def _app(cfg: DictConfig) -> None:
    from snnstudy.redact import install_log_filter

    install_log_filter()  # no password in the console or outputs/.../__main__.log
    # Heavy imports only once a job really runs (keeps --help fast).
    if "sweep" in cfg and "pipeline" in cfg:
        raise SystemExit("choose a sweep (+sweep=...) or a pipeline (+experiment=...), not both")
    if "pipeline" in cfg:
        from snnstudy.pipeline import run_pipeline

        run_pipeline(cfg)
    elif "sweep" in cfg:
        from snnstudy.study import optimize

        optimize(cfg)
    else:
        from snnstudy.job import run

        run(cfg)


def main() -> None:
    _app()


if __name__ == "__main__":
    main()
