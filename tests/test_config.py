"""The Hydra config tree composes for every option, and bad overrides fail clearly."""

import pytest
from conftest import run_cli
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf, open_dict

from snnstudy import CONF_DIR

GROUPS = sorted(p.name for p in CONF_DIR.iterdir() if p.is_dir() and not p.name.startswith("_"))
OPTIONS = [(g, p.stem) for g in GROUPS for p in sorted((CONF_DIR / g).glob("*.yaml"))]
IN_DEFAULTS = {"data", "encoding", "neuron", "topology", "arm", "train", "tracking"}


def _compose(overrides=()):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides=list(overrides), return_hydra_config=True)


def test_groups_present():
    assert IN_DEFAULTS | {"debug"} <= set(GROUPS)


@pytest.mark.parametrize("group,option", OPTIONS)
def test_every_option_composes_and_resolves(group, option):
    prefix = "" if group in IN_DEFAULTS else "+"
    cfg = _compose([f"{prefix}{group}={option}"])
    from hydra.core.hydra_config import HydraConfig

    HydraConfig.instance().set_config(cfg)  # so ${hydra:...} resolves
    with open_dict(cfg):
        del cfg["hydra"]
    resolved = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
    assert resolved["tracking"]["uri"].startswith("sqlite:////")  # absolute path


def test_defaults_are_the_papers_neuron():
    cfg = _compose()
    assert (cfg.neuron.threshold, cfg.neuron.voltage_decay, cfg.neuron.current_decay) == (1.25, 0.3, 1.0)
    assert cfg.neuron.dropout == 0.1 and cfg.neuron.norm == "mean_only"
    assert cfg.encoding.transform == "linear" and cfg.encoding.polarity == "frame_difference"
    assert cfg.arm.name == "event"


def test_log_encoding_only_changes_the_transform():
    lin, log = _compose(), _compose(["encoding=ttfs_log"])
    a, b = OmegaConf.to_container(lin.encoding), OmegaConf.to_container(log.encoding)
    assert b.pop("transform") == "log" and a.pop("transform") == "linear"
    assert a == b


def test_smoke_shrinks_the_run():
    cfg = _compose(["+debug=smoke"])
    assert cfg.train.epochs <= 2
    assert cfg.data.duration_ms <= 1000 and cfg.encoding.sample_ms <= cfg.data.duration_ms
    assert cfg.data.n_subjects * cfg.data.trials * len(cfg.data.classes) <= 100


def test_help_lists_the_groups(tmp_path):
    res = run_cli(["--help"], cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    for g in IN_DEFAULTS | {"debug"}:
        assert f"{g}:" in res.stdout


def test_unknown_key_fails_clearly(tmp_path):
    res = run_cli(["train.epochz=3"], cwd=tmp_path)
    assert res.returncode != 0
    assert "train.epochz" in res.stderr and "Traceback" not in res.stderr


def test_unknown_option_fails_clearly(tmp_path):
    res = run_cli(["arm=sonar"], cwd=tmp_path)
    assert res.returncode != 0
    assert "arm/sonar" in res.stderr and "Traceback" not in res.stderr


def test_cfg_job_works_from_any_directory(tmp_path):
    res = run_cli(["arm=depth", "train.epochs=3", "--cfg", "job"], cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "name: depth" in res.stdout and "epochs: 3" in res.stdout


def test_every_subpackage_is_packaged():
    """pyproject lists packages explicitly: a new subpackage left out breaks non-editable installs."""
    import tomllib

    from conftest import REPO

    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(REPO).parts) for p in (REPO / "snnstudy").rglob("__init__.py")}
    assert found <= listed, f"add to pyproject.toml packages: {sorted(found - listed)}"
