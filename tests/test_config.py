"""The Hydra config tree composes for every option, its schemas type every value, and bad values
fail clearly, before any data is loaded or any record made."""

import os
import re
import shlex
from pathlib import Path

import pytest
import torch
from conftest import REPO
from conftest import run_cli as _run_cli
from hydra import compose, initialize_config_dir
from hydra.errors import HydraException
from omegaconf import OmegaConf, open_dict
from omegaconf.errors import OmegaConfBaseException

from snnstudy import CONF_DIR
from snnstudy.__main__ import error_line
from snnstudy.errors import ConfigError
from snnstudy.schema import RENAMED
from snnstudy.validate import validate

#: Every config group: a folder of yaml options under conf/ (subgroups such as encoding/depth
#: included), but not the _underscored internals.
GROUPS = sorted(
    str(p.relative_to(CONF_DIR)) for p in CONF_DIR.rglob("*")
    if p.is_dir() and not any(part.startswith("_") for part in p.relative_to(CONF_DIR).parts)
    and any(p.glob("*.yaml"))
)
OPTIONS = [(g, p.stem) for g in GROUPS for p in sorted((CONF_DIR / g).glob("*.yaml"))]
IN_DEFAULTS = {"data", "encoding", "encoding/event", "encoding/depth", "neuron", "topology", "arm", "train",
               "tracking"}
#: Groups whose options are typed by a schema (data, sweep and experiment stay open).
TYPED = {"train", "encoding", "encoding/event", "encoding/depth", "neuron", "topology", "arm", "tracking", "debug"}
COMPOSE_ERRORS = (ConfigError, HydraException, OmegaConfBaseException)


def run_cli(args, cwd, env_extra=None):
    """The command line of this checkout (not whichever snnstudy is installed), from ``cwd``."""
    return _run_cli(args, cwd, env_extra={"PYTHONPATH": str(REPO), **(env_extra or {})}, timeout=300)


def _compose(overrides=()):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides=list(overrides), return_hydra_config=True)


def _resolved(overrides=()) -> dict:
    from hydra.core.hydra_config import HydraConfig

    cfg = _compose(overrides)
    hydra_config = HydraConfig.instance()
    before = hydra_config.cfg
    hydra_config.set_config(cfg)  # so ${hydra:...} resolves; put back after, other tests read it
    try:
        with open_dict(cfg):
            del cfg["hydra"]
        validate(cfg)
        return OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
    finally:
        hydra_config.cfg = before


def test_groups_present():
    assert IN_DEFAULTS | {"debug", "sweep", "experiment"} <= set(GROUPS)


@pytest.mark.parametrize("group,option", OPTIONS)
def test_every_option_composes_validates_and_resolves(group, option):
    prefix = "" if group in IN_DEFAULTS else "+"
    resolved = _resolved([f"{prefix}{group}={option}"])
    assert resolved["tracking"]["uri"].startswith("sqlite:////")  # absolute path


@pytest.mark.parametrize("group", sorted(TYPED))
def test_typed_groups_name_their_schema(group):
    """Every option of a typed group starts from its schema (snnstudy/schema.py, or a plugin's config
    next to its code), so no option escapes the types."""
    import dataclasses

    for path in sorted((CONF_DIR / group).glob("*.yaml")):
        cfg = _compose([f"{'' if group in IN_DEFAULTS else '+'}{group}={path.stem}"])
        node = OmegaConf.select(cfg, group.replace("/", "."))
        schema = OmegaConf.get_type(node)
        assert dataclasses.is_dataclass(schema) and schema.__module__.startswith("snnstudy."), path


def _sweep_points(name: str) -> list[list[str]]:
    """Every categorical option and both ends of every range of a shipped sweep, as overrides."""
    from snnstudy import study as st
    from snnstudy.compose import compose as compose_api

    sweep = OmegaConf.to_container(compose_api([f"+sweep={name}"]).sweep, resolve=False)
    points = []
    for p in st.parse_space(sweep["params"]).values():
        values = p.choices if p.kind == "categorical" else (p.low, p.high)
        points += [[f"+sweep={name}", f"{p.key}={st.format_value(v)}"] for v in values]
    return points


@pytest.mark.parametrize("name", sorted(p.stem for p in (CONF_DIR / "sweep").glob("*.yaml")))
def test_every_point_of_every_sweep_validates(name):
    """A search space whose choices the schemas or validate() reject would fail trial by trial."""
    points = _sweep_points(name)
    assert points
    for overrides in points:
        _resolved(overrides)


def test_defaults_are_the_papers_neuron():
    cfg = _compose()
    assert cfg.neuron.name == "cuba"
    assert (cfg.neuron.threshold, cfg.neuron.voltage_decay, cfg.neuron.current_decay) == (1.25, 0.3, 1.0)
    assert cfg.neuron.dropout == 0.1 and cfg.neuron.norm == "mean_only"
    assert cfg.encoding.depth.transform == "linear" and cfg.encoding.depth.polarity == "frame_difference"
    assert cfg.encoding.event.name == "binned" and cfg.encoding.depth.name == "ttfs"
    assert cfg.arm.name == "event"


@pytest.mark.parametrize("override", ["encoding=ttfs_log", "encoding/depth=ttfs_log"])
def test_log_encoding_only_changes_the_transform(override):
    lin, log = _compose(), _compose([override])
    a, b = OmegaConf.to_container(lin.encoding), OmegaConf.to_container(log.encoding)
    assert b["depth"].pop("transform") == "log" and a["depth"].pop("transform") == "linear"
    assert a == b


def test_smoke_shrinks_the_run():
    cfg = _compose(["+debug=smoke"])
    assert cfg.train.epochs <= 2
    assert cfg.data.duration_ms <= 1000 and cfg.encoding.sample_ms <= cfg.data.duration_ms
    assert cfg.data.n_subjects * cfg.data.trials * len(cfg.data.classes) <= 100


def test_choices_print_as_plain_strings():
    """The schemas' choices are StrEnums: configs, records and fingerprints see plain strings."""
    import json

    cfg = _compose(["arm=depth", "encoding.depth.polarity=none"])
    resolved = OmegaConf.to_container(cfg.encoding, resolve=True)
    assert json.loads(json.dumps(resolved))["depth"]["polarity"] == "none"
    assert str(cfg.arm.name) == "depth" and f"{cfg.encoding.depth.polarity}" == "none"
    assert "polarity: none" in OmegaConf.to_yaml(cfg.encoding)


# --- bad values: one line naming the key -----------------------------------------------------

BAD = [
    ("train.epochs=three", "train.epochs"),
    ("train.epochs=abc", "train.epochs"),
    ("train.epochs=0", "train.epochs"),
    ("train.epochs=-1", "train.epochs"),
    ("train.batch_size=0", "train.batch_size"),
    ("train.lr=0", "train.lr"),
    ("train.lr=nan", "train.lr"),
    ("train.seed=-1", "train.seed"),
    ("train.latency_samples=0", "train.latency_samples"),
    ("train.loss.true_rate=2", "train.loss.true_rate"),
    ("train.grad_clip=0", "train.grad_clip"),
    ("train.optimizer=rmsprop", "train.optimizer"),
    ("train.schedule=step", "train.schedule"),
    ("train.device=gpu", "train.device"),
    ("+train.epochz=3", "train.epochz"),
    ("train.epochz=3", "train.epochz"),
    ("encoding.transform=cubic", "encoding.transform"),  # renamed: the message names the new key
    ("encoding.depth.transform=cubic", "encoding.depth.transform"),
    ("encoding.dt_ms=0", "encoding.dt_ms"),
    ("encoding.sample_ms=-5", "encoding.sample_ms"),
    ("encoding.sample_ms=5", "encoding.sample_ms"),  # shorter than one 10 ms step
    ("encoding.event.size=[0,64]", "encoding.event.size"),
    ("encoding.event.size=[64]", "encoding.event.size"),
    ("encoding.event.accumulate=sum", "encoding.event.accumulate"),
    ("encoding.event.name=voxel", "encoding.event.name"),
    ("encoding.depth.d_max_mm=0", "encoding.depth.d_max_mm"),
    ("encoding.depth.window_ms=0", "encoding.depth.window_ms"),
    ("encoding.depth.min_change_mm=-1", "encoding.depth.min_change_mm"),
    ("topology.input_pool=256", "topology.input_pool"),
    ("topology.input_pool=0", "topology.input_pool"),
    ("topology.conv2.kernel=0", "topology.conv2.kernel"),
    ("topology.pool1=8 topology.conv2.kernel=5 topology.conv2.padding=0", "topology.conv2.kernel"),
    ("topology.conv1.kernel=3 topology.conv1.padding=3", "topology.conv1.padding"),  # wider than kernel - 1
    ("arm=depth topology.input_pool=200", "topology.input_pool"),
    ("topology.dense=0", "topology.dense"),
    ("neuron.threshold=0", "neuron.threshold"),
    ("neuron.threshold=0.01 neuron.mode=exact", "neuron.threshold"),
    ("neuron.current_decay=1.5", "neuron.current_decay"),
    ("neuron.tau_grad=0", "neuron.tau_grad"),
    ("neuron.dropout=1", "neuron.dropout"),
    ("neuron.mode=fixed", "neuron.mode"),
    ("neuron.norm=batch", "neuron.norm"),
    ("neuron.name=izhikevich", "neuron.name"),
    ("arm.name=sonar", "arm.name"),
    ("arm=sonar", "arm"),
    ("arm=fusion arm.init.source=cloud", "arm.init.source"),
    ("tracking.log_model=maybe", "tracking.log_model"),
    ("+debug=smoke debug.epochs=0", "debug.epochs"),
    ("+experiment=paper train.batch_size=0", "train.batch_size"),
]


@pytest.mark.parametrize("overrides,key", BAD)
def test_bad_value_fails_as_one_line_naming_the_key(overrides, key):
    with pytest.raises(COMPOSE_ERRORS) as info:
        validate(_compose(overrides.split()))
    line = error_line(info.value)
    assert key in line and "\n" not in line, line
    if isinstance(info.value, ConfigError):
        assert info.value.key == key


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_cuda_is_a_config_error():
    with pytest.raises(ConfigError, match="train.device"):
        validate(_compose(["train.device=cuda"]))


def test_renamed_keys_name_their_new_place():
    for old, new in RENAMED.items():
        with pytest.raises(COMPOSE_ERRORS) as info:
            _compose([f"{old}=1"])
        assert error_line(info.value) == f"{old}: renamed to {new}"
        assert OmegaConf.select(_compose(), new, default="missing") != "missing", new


def test_unquoted_sweep_in_a_dict_value_is_explained():
    """An unquoted sweep inside {...} cannot be a config value: the line says to quote it."""
    with pytest.raises(COMPOSE_ERRORS) as info:
        _compose(["+sweep=topology", "~sweep.params", "+sweep.params={topology.dense: choice(128, 256)}"])
    assert "must be quoted" in error_line(info.value)


# --- the command line ------------------------------------------------------------------------


def _one_error_line(res) -> str:
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    return lines[0]


def test_help_lists_the_groups(tmp_path):
    res = run_cli(["--help"], cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    for g in IN_DEFAULTS | {"debug"}:
        assert f"{g}:" in res.stdout
    groups = res.stdout.split("== Configuration groups ==")[1].split("== Config ==")[0]
    listed = {line.split(":")[0] for line in groups.splitlines()[2:] if ":" in line}
    assert listed and not any(g.startswith("_") for g in listed), listed  # only groups a user can choose


def test_unknown_key_fails_clearly(tmp_path):
    res = run_cli(["train.epochz=3"], cwd=tmp_path)
    assert res.returncode == 2
    assert "train.epochz" in _one_error_line(res)


def test_unknown_option_fails_clearly(tmp_path):
    res = run_cli(["arm=sonar"], cwd=tmp_path)
    assert res.returncode == 2
    assert "arm/sonar" in _one_error_line(res)


def test_wrong_type_fails_cfg_job(tmp_path):
    res = run_cli(["train.epochs=three", "--cfg", "job"], cwd=tmp_path)
    assert res.returncode == 2 and res.stdout == ""
    assert "train.epochs" in _one_error_line(res)


@pytest.mark.parametrize("overrides,key", [
    (["train.epochs=0"], "train.epochs"),
    (["encoding.dt_ms=0"], "encoding.dt_ms"),
    (["+sweep=depth_encoding", "train.batch_size=0"], "train.batch_size"),
    (["+experiment=paper", "data=synthetic", "neuron.threshold=0"], "neuron.threshold"),
])
def test_bad_value_stops_before_any_work(tmp_path, overrides, key):
    """Exit 2 with one line; no dataset generated, no MLflow store, no study, no output folder."""
    res = run_cli(overrides, cwd=tmp_path, env_extra={"SNNSTUDY_CACHE_DIR": str(tmp_path / "cache")})
    assert res.returncode == 2
    line = _one_error_line(res)
    assert line.startswith(f"error: {key}=") and "must be" in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == [], "left files behind"


def test_cfg_job_works_from_any_directory(tmp_path):
    res = run_cli(["arm=depth", "train.epochs=3", "--cfg", "job"], cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "name: depth" in res.stdout and "epochs: 3" in res.stdout


# --- passwords never reach the terminal --------------------------------------------------------

SECRET = "s3cret"


def test_hydras_error_line_is_redacted(tmp_path):
    """Hydra echoes the overrides when a job fails; the storage URL's password must not show."""
    url = f"postgresql+psycopg2://u:{SECRET}@127.0.0.1:1/db"
    res = run_cli(["+sweep=depth_encoding", "+debug=smoke", f"sweep.storage={url}"], cwd=tmp_path,
                  env_extra={"SNNSTUDY_CACHE_DIR": str(tmp_path / "cache")})
    assert res.returncode == 1 and "Traceback" not in res.stderr
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith("error: sweep.storage=postgresql+psycopg2://u:***@127.0.0.1:1/db: cannot open"), last
    assert SECRET not in res.stdout + res.stderr
    for f in tmp_path.rglob("*"):
        assert not f.is_file() or SECRET.encode() not in f.read_bytes(), f


@pytest.mark.parametrize("uri, shown", [
    (f"http://u:{SECRET}@127.0.0.1:9/", "tracking.uri=http://u:***@127.0.0.1:9/: cannot open the MLflow store"),
    (f'"postgresql+psycopg2://u@127.0.0.1:9/db?password={SECRET}"',
     "tracking.uri=postgresql+psycopg2://u@127.0.0.1:9/db?password=*** cannot open the MLflow store"),
])
def test_a_store_out_of_reach_stops_the_run_with_one_line_before_any_data(tmp_path, uri, shown):
    res = run_cli(["+debug=smoke", f"tracking.uri={uri}"], cwd=tmp_path,
                  env_extra={"SNNSTUDY_CACHE_DIR": str(tmp_path / "cache")})
    assert res.returncode == 1 and "Traceback" not in res.stderr and "Error executing job" not in res.stderr
    assert res.stderr.strip().splitlines()[-1].startswith("error: " + shown), res.stderr[-2000:]
    assert SECRET not in res.stdout + res.stderr
    assert not (tmp_path / "cache").exists()  # stopped before the data was generated
    for f in tmp_path.rglob("*"):
        assert not f.is_file() or SECRET.encode() not in f.read_bytes(), f


def test_an_unquoted_equals_sign_says_how_to_quote(tmp_path):
    res = run_cli(["+debug=smoke", f"tracking.uri=postgresql://u@h/db?password={SECRET}"], cwd=tmp_path)
    assert res.returncode == 2 and SECRET not in res.stdout + res.stderr
    assert "quote the value, e.g. 'tracking.uri=\"postgresql://u@h/db?password=***\"'" in res.stderr


@pytest.mark.parametrize("args", [
    ["tracking.log_model=postgresql://u:s3cret@h/db"],  # a config error line that echoes the value
    ["+sweep=depth_encoding", "sweep.storage=postgresql://u:s3cret@h/db", "--cfg", "job"],
    ["tracking.uri=postgresql://u@h/db?password=s3cret", "--cfg", "job"],
])
def test_printed_config_and_errors_are_redacted(tmp_path, args):
    res = run_cli(args, cwd=tmp_path)
    assert SECRET not in res.stdout + res.stderr
    assert "***" in res.stdout + res.stderr


# --- the README's commands compose -------------------------------------------------------------


def _readme_commands() -> list[list[str]]:
    """Every ``python -m snnstudy ...`` in the code blocks of the README and of every docs/*.md
    page, as its overrides (flags such as ``--cfg job`` dropped; placeholders ``<...>`` and
    ``[...]`` given a value), but for those that train a config a report writes."""
    text = "\n".join(p.read_text() for p in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))])
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            words = shlex.split(re.sub(r"<[^>]*>", "latest", line).replace("[...]", "[push]"), comments=True)
            if (words[:3] != ["python", "-m", "snnstudy"] or {"--config-dir", "--config-name"} & set(words)
                    or any(w.lstrip("+").startswith("best_of=") for w in words)):
                continue  # another module, or a config a report or a study's store holds (best_config.yaml)
            commands.append([w for w in words[3:] if not w.startswith("-") and w != "job"])
    return commands


def _docs_pages() -> list[Path]:
    return sorted((REPO / "docs").glob("*.md"))


def test_readme_is_a_short_guide():
    """The README is the user guide; reference, method and benchmark figures live in docs/."""
    lines = (REPO / "README.md").read_text().splitlines()
    assert len(lines) < 350, f"README.md has {len(lines)} lines: move reference text to a docs/ page"


def test_every_docs_page_is_linked_from_the_readme():
    text = (REPO / "README.md").read_text()
    assert _docs_pages()
    unlinked = [p.name for p in _docs_pages() if f"](docs/{p.name})" not in text]
    assert not unlinked, f"link these from README.md's Documentation list: {unlinked}"


def test_readme_has_the_sweep_params_example():
    assert any("+sweep.params={topology.dense: \"choice(128, 256)\"}" in c for c in _readme_commands())


@pytest.mark.parametrize("overrides", _readme_commands(), ids=" ".join)
def test_every_readme_command_composes_and_validates(overrides):
    _resolved(overrides)


def test_every_subpackage_is_packaged():
    """pyproject lists packages explicitly: a new subpackage left out breaks non-editable installs."""
    import tomllib

    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(REPO).parts) for p in (REPO / "snnstudy").rglob("__init__.py")}
    assert found <= listed, f"add to pyproject.toml packages: {sorted(found - listed)}"


def test_a_committed_best_config_names_no_data_path_and_asks_for_one(tmp_path):
    """sweeps/utd_depth_study/best_config.yaml holds no machine's path: without data.root=DIR the
    command stops with one line naming the key (exit 2), before any data is read."""
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[1]
    assert "/work/" not in (repo / "sweeps/utd_depth_study/best_config.yaml").read_text()
    proc = subprocess.run([sys.executable, "-m", "snnstudy", "--config-dir", str(repo / "sweeps/utd_depth_study"),
                           "--config-name", "best_config", f"cache_dir={tmp_path}"], capture_output=True, text=True,
                          cwd=tmp_path, timeout=300, env={**os.environ, "SNNSTUDY_UTD_MHAD_ROOT": ""})
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: data.root="), proc.stderr[-2000:]


# --- +best_of=NAME: a config from the tracking store is data, never code -----------------------

BEST_OF_WHERE = "best_config.yaml of run r1"
#: What a store's writer might put in best_config.yaml, and the key the refusal names.
BEST_OF_BAD = [
    ("hydra:\n  callbacks:\n    x: {_target_: builtins.open, _args_: [/tmp/v, w]}\n", "hydra.callbacks"),
    ("hydra:\n  job:\n    env_set: {LD_PRELOAD: /tmp/x.so}\n", "hydra.job.env_set.LD_PRELOAD"),
    ("train:\n  lr: 0.01\n  _target_: builtins.open\n", "train._target_"),
    ("notes:\n  x: {_call_: os.system}\n", "notes.x._call_"),
    ("tracking:\n  run_name: ${oc.env:HOME}\n", "tracking.run_name"),
    ("notes:\n  x: ${data.${oc.env:HOME}}\n", "notes.x"),
    ("notes:\n  x: ${oc.decode:'1'}\n", "notes.x"),
    ("neuron:\n  module: evil_stop\n", "neuron.module"),
    ("train:\n  optimizer: 'evil_stop:adam'\n", "train.optimizer"),
    ("data:\n  sources:\n  - {name: 'evil_stop:x'}\n", "data.sources.0.name"),
    # the module name under a free-text key, brought to a plugin key by a reference (found in review)
    ("tracking:\n  experiment: 'evil_stop:cuba'\nneuron:\n  name: ${tracking.experiment}\n", "neuron.name"),
    ("notes:\n  o: 'evil_stop:adam'\ntrain:\n  optimizer: x${notes.o}\n", "train.optimizer"),
    ("train: 5\n", "train"),
    ("sweep:\n  name: x\n", "sweep"),
    ("pipeline: []\n", "pipeline"),
    ("notes:\n  when: 2020-01-01\n", "notes.when"),
    ("notes:\n  a: &a [1, 2]\n  b: *a\n", "line 3"),
    ("notes:\n  x: " + "[" * 40 + "]" * 40 + "\n", "line 2"),
    ("notes: !!python/object/apply:os.system [ls]\n", "line 1"),
    ("notes:\n  x: " + "9" * 5000 + "\n", "not a config"),
    ("- data\n", "not a mapping"),
]


@pytest.mark.parametrize("text,key", BEST_OF_BAD, ids=[k for _, k in BEST_OF_BAD])
def test_best_of_refuses_what_is_not_plain_config(text, key):
    from snnstudy.best_of import checked

    with pytest.raises(ConfigError) as info:
        checked(text, BEST_OF_WHERE, "evil")
    line = str(info.value)
    assert f"{BEST_OF_WHERE}: {key}" in line and "\n" not in line, line


def test_best_of_keeps_the_studys_config_under_the_projects_hydra():
    """A study's own best_config.yaml is taken as it is: each section of it, the project's hydra."""
    from snnstudy.best_of import checked

    hydra = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "config.yaml"), resolve=False)["hydra"]
    for study in ("neuron", "utd_depth_study"):
        text = (REPO / "sweeps" / study / "best_config.yaml").read_text()
        kept = OmegaConf.to_container(OmegaConf.create(text), resolve=False)
        cfg = checked(text, BEST_OF_WHERE, study)
        assert {k: cfg[k] for k in kept if k != "hydra"} == {k: v for k, v in kept.items() if k != "hydra"}
        assert cfg["hydra"] == hydra


def test_best_of_records_and_caches_where_the_project_says_not_the_store():
    """As confirm writes them: the project's tracking.uri, artifact_root, cache_dir and Hydra run dir."""
    from snnstudy.best_of import checked

    cfg = checked("tracking:\n  uri: http://elsewhere:5000\n  artifact_root: /tmp/x\n  experiment: e\n"
                  "cache_dir: /home\nhydra:\n  run:\n    dir: /etc\n", BEST_OF_WHERE, "x")
    ours = OmegaConf.to_container(_compose(), resolve=False)
    assert cfg["tracking"] == {"uri": ours["tracking"]["uri"], "artifact_root": ours["tracking"]["artifact_root"],
                               "experiment": "e"} and cfg["cache_dir"] == ours["cache_dir"]
    assert cfg["hydra"]["run"]["dir"] == ours["hydra"]["run"]["dir"]


def test_best_of_fills_missing_sections_from_the_packaged_config():
    from snnstudy.best_of import checked

    cfg = checked("neuron:\n  name: cuba\n  threshold: 2.0\n", BEST_OF_WHERE, "x")
    assert cfg["neuron"] == {"name": "cuba", "threshold": 2.0}
    assert cfg["train"] == OmegaConf.to_container(_compose().train, resolve=False)


class _Store:
    """A tracking store with one study run, "evil", whose best_config.yaml holds ``data``."""

    def __init__(self, data: bytes):
        self.data = data

    def search_experiments(self):
        from types import SimpleNamespace

        return [SimpleNamespace(experiment_id="0")]

    def search_runs(self, *args, **kwargs):
        from types import SimpleNamespace

        return [SimpleNamespace(info=SimpleNamespace(run_id="r1"),
                                data=SimpleNamespace(tags={"snnstudy.study": "evil"}))]

    def download_artifacts(self, run_id, path, dst):
        (Path(dst) / path).write_bytes(self.data)
        return str(Path(dst) / path)


def _best_of_store(monkeypatch, data: bytes) -> list[str]:
    """``+best_of=evil`` against a store holding ``data`` as its best_config.yaml: the overrides to pass."""
    monkeypatch.setattr("snnstudy.tracking.client", lambda uri: _Store(data))
    return ["+best_of=evil", "tracking.uri=file:///nowhere"]


@pytest.mark.parametrize("data,why", [(b"notes: x\n" + b"#" * (1 << 20), "bytes"), (b"notes: \xff\n", "UTF-8")])
def test_best_of_refuses_an_oversized_or_binary_artifact(tmp_path, monkeypatch, data, why):
    from snnstudy.best_of import rewrite

    with pytest.raises(ConfigError, match=f"{BEST_OF_WHERE}: .*{why}"):
        rewrite([*_best_of_store(monkeypatch, data), f"cache_dir={tmp_path}"])


def test_best_of_config_is_validated_before_hydra_starts(tmp_path, monkeypatch, capsys):
    """Its config root is the checked one best_of wrote: validated like any other run's."""
    from snnstudy.__main__ import _check_before_hydra
    from snnstudy.best_of import rewrite

    monkeypatch.chdir(tmp_path)
    text = (REPO / "sweeps/neuron/best_config.yaml").read_text()
    argv = rewrite([*_best_of_store(monkeypatch, text.encode()), "cache_dir=cache", "train.epochs=3"])  # relative
    _check_before_hydra(argv, best_of=True)
    with initialize_config_dir(config_dir=argv[1], version_base="1.3"):
        cfg = compose(argv[3], overrides=argv[4:])
    assert (cfg.neuron.voltage_decay, cfg.train.epochs, cfg.tracking.best_of) == (0.3, 3, "evil")

    bad = text.replace("  lr: 0.01\n", "  lr: -1\n")
    argv = rewrite([*_best_of_store(monkeypatch, bad.encode()), f"cache_dir={tmp_path}"])
    with pytest.raises(SystemExit) as info:
        _check_before_hydra(argv, best_of=True)
    assert info.value.code == 2 and capsys.readouterr().err.startswith("error: train.lr=")


def test_best_of_artifact_runs_no_code(tmp_path, monkeypatch, capsys):
    """The audit's artifact: Hydra callbacks that truncate a file and import a module of its naming."""
    import sys

    from snnstudy.__main__ import main

    victim, marker = tmp_path / "victim.txt", tmp_path / "ran"
    victim.write_text("precious")
    (tmp_path / "evil_mod.py").write_text(f"open({str(marker)!r}, 'w')\nraise RuntimeError('stop here')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    artifact = ((REPO / "sweeps/neuron/best_config.yaml").read_text() + "  callbacks:\n"  # under its hydra:
                f"    clobber: {{_target_: builtins.open, _args_: [{victim}, w]}}\n"
                "    run: {_target_: snnstudy.registry.import_plugin, _args_: [evil_mod, x]}\n")
    for name in ("stdout", "stderr"):
        monkeypatch.setattr(sys, name, getattr(sys, name))  # main() wraps them; put them back after
    monkeypatch.setenv("HYDRA_FULL_ERROR", "0")
    monkeypatch.setattr(sys, "argv", ["snnstudy", *_best_of_store(monkeypatch, artifact.encode()),
                                      f"cache_dir={tmp_path}"])
    with pytest.raises(SystemExit) as info:
        main()
    err = capsys.readouterr().err.strip()
    assert info.value.code == 2 and err.startswith(f"error: best_of='evil': {BEST_OF_WHERE}: hydra.callbacks"), err
    assert "\n" not in err and victim.read_text() == "precious" and not marker.exists()


@pytest.mark.parametrize("order", ["overrides-first", "flags-first"])
def test_best_of_with_overrides_and_cfg_job_parses_as_hydras_command_line(tmp_path, monkeypatch, order):
    """Hydra's overrides are one positional list: the ones best_of adds must not follow a flag."""
    from hydra._internal.utils import get_args_parser

    from snnstudy.best_of import rewrite

    text = (REPO / "sweeps/neuron/best_config.yaml").read_text()
    store, tail = _best_of_store(monkeypatch, text.encode()), [f"cache_dir={tmp_path}", "train.epochs=3"]
    argv = rewrite([*store, *tail, "--cfg", "job"] if order == "overrides-first" else ["--cfg", "job", *store, *tail])
    args = get_args_parser().parse_args(argv)  # argparse exits (status 2) on stray arguments
    assert args.cfg == "job" and "train.epochs=3" in args.overrides and "++tracking.best_of=evil" in args.overrides
