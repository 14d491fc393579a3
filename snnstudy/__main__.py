"""`python -m snnstudy`: compose conf/config.yaml with the command line; train one arm, run a
study when a sweep is selected (`+sweep=NAME`), or a pipeline of arms (`+experiment=paper`).

A bad config stops here, before any data is loaded or any record made: as one line naming the
key, the value and what is allowed, with exit status 2 and no traceback. Everything this
process prints passes through ``snnstudy.redact`` (Hydra echoes the overrides, which may hold a
database password). ``HYDRA_FULL_ERROR=1`` still shows Hydra's full traceback.
"""

import dataclasses
import os
import sys

import hydra
from omegaconf import DictConfig

import snnstudy._shadow  # noqa: F401  (a folder named snnstudy hiding the package: one line)
from snnstudy import CONF_DIR
from snnstudy.errors import ConfigError, StopError, disk_fault_line, first_line
from snnstudy.redact import redact

#: Exit status of a config that is not allowed (argparse's "usage error").
CONFIG_ERROR_STATUS = 2
#: Exit status of a run stopped by a ``StopError`` (a store out of reach, a corrupt file, ...).
STOP_STATUS = 1
#: The user asked for full tracebacks (main() sets the variable itself so Hydra raises to us).
_FULL_ERROR = os.environ.get("HYDRA_FULL_ERROR", "") not in ("", "0")


class RedactedStream:
    """A text stream whose every write is redacted first; everything else is the stream's."""

    def __init__(self, stream):
        self._stream = stream

    def write(self, text: str) -> int:
        self._stream.write(redact(text))
        return len(text)

    def writelines(self, lines) -> None:
        for line in lines:
            self.write(line)

    def __getattr__(self, name):
        return getattr(self._stream, name)


def error_line(exc: BaseException) -> str:
    """One line for a config error: ours, or Hydra's / OmegaConf's while composing."""
    from hydra.errors import MissingConfigException, OverrideParseException
    from omegaconf.errors import ConfigAttributeError, ConfigKeyError, OmegaConfBaseException

    from snnstudy.schema import RENAMED

    if isinstance(exc, ConfigError):
        return str(exc)
    if isinstance(exc, OverrideParseException):
        key, sep, value = (exc.override or "").partition("=")
        if sep and "=" in value and not value.startswith(("'", '"')):
            return (f"{exc.override}: Hydra reads a second '=' as the end of the value; quote the value, "
                    f"e.g. '{key}=\"{value}\"'")
        return f"{exc.override}: {first_line(exc.message)}"
    if isinstance(exc, MissingConfigException) and exc.missing_cfg_file:
        group, _, option = exc.missing_cfg_file.rpartition("/")
        if exc.options:
            return f"{group}={option}: no option {exc.missing_cfg_file!r}; choose one of {sorted(exc.options)}"
        return f"{exc.missing_cfg_file}: {first_line(str(exc))}"
    cause = exc if isinstance(exc, OmegaConfBaseException) else (exc.__cause__ or exc.__context__)
    if not isinstance(cause, OmegaConfBaseException):
        return first_line(str(exc))
    key = cause.full_key or ""
    if getattr(cause.object_type, "__name__", "").endswith("Sweep"):
        # a sweep (choice(...), ...) inside a {...} value is parsed as an object, not as text
        override = str(exc).split("override ", 1)[-1].splitlines()[0]
        return (f"{override}: a sweep inside {{...}} must be quoted, e.g. "
                "'+sweep.params={topology.dense: \"choice(128, 256)\"}'")
    if isinstance(cause, ConfigKeyError | ConfigAttributeError):
        if key in RENAMED:
            return f"{key}: renamed to {RENAMED[key]}"
        if dataclasses.is_dataclass(cause.object_type):
            return f"{key}: no such key; the keys here are {[f.name for f in dataclasses.fields(cause.object_type)]}"
        return f"{key}: no such key ({first_line(cause.msg or str(cause))})"
    return f"{key}: {first_line(cause.msg or str(cause))}" if key else first_line(str(exc))


def _stop(exc: BaseException) -> None:
    """One line and the exit status: 1 for a run stopped by a ``StopError``, 2 for a config."""
    if isinstance(exc, StopError):
        print(f"error: {redact(first_line(exc))}", file=sys.stderr)
        raise SystemExit(STOP_STATUS)
    print(f"error: {redact(error_line(exc))}", file=sys.stderr)
    raise SystemExit(CONFIG_ERROR_STATUS)


def _check(cfg) -> None:
    from snnstudy.validate import validate

    try:
        validate(cfg)
    except ConfigError as exc:
        _stop(exc)


def _check_before_hydra(argv: list[str], best_of: bool = False) -> None:
    """Compose and validate the command line's config before Hydra does anything with it, so a
    bad value fails ``--cfg job`` too and leaves no output folder behind. ``best_of``: the
    config root is the one ``best_of.rewrite`` wrote, checked like the packaged one. Multirun
    sweeps and the user's own config roots are left to Hydra (each job is checked in ``_app``)."""
    from hydra._internal.utils import get_args_parser

    args = get_args_parser().parse_args(argv)
    if (args.help or args.hydra_help or args.info or args.shell_completion or args.multirun
            or args.experimental_rerun):
        return
    if best_of:
        from hydra import compose, initialize_config_dir

        with initialize_config_dir(config_dir=args.config_dir, version_base="1.3"):
            _check(compose(args.config_name, overrides=args.overrides))
        return
    if args.config_name or args.config_path or args.config_dir:
        return
    from snnstudy.compose import compose

    _check(compose(args.overrides))


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def _app(cfg: DictConfig) -> None:
    from snnstudy.redact import install_log_filter

    install_log_filter()  # no password in the console or outputs/.../__main__.log
    # Heavy imports only once a job really runs (keeps --help fast).
    if "sweep" in cfg and "pipeline" in cfg:
        raise SystemExit("choose a sweep (+sweep=...) or a pipeline (+experiment=...), not both")
    _check(cfg)
    try:
        if "pipeline" in cfg:
            from snnstudy.pipeline import run_pipeline

            run_pipeline(cfg)
        elif "sweep" in cfg:
            from snnstudy.study import optimize

            optimize(cfg)
        else:
            from snnstudy.job import run

            run(cfg)
    except (StopError, ConfigError) as exc:  # stopped here, not raised to Hydra, which prints its own line first
        if _FULL_ERROR:
            raise
        _stop(exc)
    except Exception as exc:  # a full or read-only disk is no bug of ours: one line naming the path
        line = disk_fault_line(exc)
        if line is None or _FULL_ERROR:
            raise
        _stop(StopError(line))


def main() -> None:
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    sys.stdout, sys.stderr = RedactedStream(sys.stdout), RedactedStream(sys.stderr)
    os.environ["HYDRA_FULL_ERROR"] = "1"  # Hydra raises its errors to us instead of printing them
    try:
        from snnstudy.best_of import rewrite

        argv = rewrite(sys.argv[1:])  # +best_of=NAME: the study's recommended config, checked
        best_of, sys.argv[1:] = argv != sys.argv[1:], argv
        _check_before_hydra(argv, best_of)
        _app()
    except (ConfigError, HydraException, OmegaConfBaseException) as exc:
        if _FULL_ERROR:
            raise
        _stop(exc)
    except OSError as exc:  # Hydra's own output folder on a full or read-only disk
        line = disk_fault_line(exc)
        if line is None or _FULL_ERROR:
            raise
        _stop(StopError(line))
    except KeyboardInterrupt:  # Ctrl-C: the run's own clean-up has marked it KILLED; no traceback
        if _FULL_ERROR:
            raise
        print("interrupted: a run already started is recorded as KILLED; a dataset build resumes where it "
              "stopped", file=sys.stderr)
        raise SystemExit(130) from None


if __name__ == "__main__":
    main()
