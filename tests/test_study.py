"""Studies: the sweep grammar, validation, workers, resume, failures, killed workers."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest
from conftest import TINY_DATA
from mlflow.tracking import MlflowClient
from optuna.trial import TrialState

from snnstudy import CONF_DIR
from snnstudy import study as st
from snnstudy.errors import ConfigError
from snnstudy.records import BASELINE_ATTR, PARENT_RUN_ATTR


def _sample(param, n=60):
    s = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    return [param.suggest(s.ask()) for _ in range(n)]


def test_range_excludes_stop_like_hydra():
    p = st.parse_space({"x": "range(1,3)"})["x"]
    assert (p.kind, p.low, p.high) == ("int", 1, 2)
    assert set(_sample(p)) == {"1", "2"}
    p = st.parse_space({"x": "range(0, 10, 4)"})["x"]
    assert set(_sample(p)) == {"0", "4", "8"}


def test_grammar_maps_to_optuna_distributions():
    space = st.parse_space({
        "a": "choice(ttfs_linear, ttfs_log)",
        "b": "interval(0.5, 2.0)",
        "c": "int(interval(1, 5))",
        "d": "tag(log, interval(1e-4, 1e-1))",
        "e": "choice([64,64], [32,32])",
        "f": "choice(5, 10)",
    })
    assert space["a"].kind == "categorical" and space["a"].choices == ("ttfs_linear", "ttfs_log")
    assert space["b"].kind == "float" and not space["b"].log
    assert all(0.5 <= float(v) <= 2.0 for v in _sample(space["b"]))
    assert space["c"].kind == "int" and set(_sample(space["c"])) == {"1", "2", "3", "4", "5"}
    assert space["d"].log and all(1e-4 <= float(v) <= 1e-1 for v in _sample(space["d"]))
    assert set(_sample(space["e"])) == {"[64,64]", "[32,32]"}
    assert space["f"].choices == (5, 10)  # native values reach Optuna (plots, importances)


def test_nested_params_from_the_command_line():
    assert set(st.parse_space({"encoding": {"depth": {"polarity": "choice(none, frame_difference)"}}})) == {
        "encoding.depth.polarity"}


def test_not_a_sweep_is_rejected():
    with pytest.raises(ValueError, match="sweep.params.x"):
        st.parse_space({"x": "3"})


def test_unknown_key_or_option_fails_before_any_trial():
    base = ["+sweep=depth_encoding"]
    with pytest.raises(ValueError, match="encoding.depth.polarty"):
        st.validate_space(st.parse_space({"encoding.depth.polarty": "choice(none, frame_difference)"}), base)
    with pytest.raises(ValueError, match="ttfs_cubic"):
        st.validate_space(st.parse_space({"encoding": "choice(ttfs_linear, ttfs_cubic)"}), base)
    with pytest.raises(ValueError, match="neuron.treshold"):
        st.validate_space(st.parse_space({"neuron.treshold": "interval(0.5, 2.0)"}), base)
    st.validate_space(st.parse_space({"neuron.threshold": "interval(0.5, 2.0)"}), base)


SPACE = "{encoding.dt_ms: 'choice(10, 20)', encoding.sample_ms: 'choice(200, 300)'}"


def _study_cmd(root, *extra, space=SPACE):
    return [
        sys.executable, "-m", "snnstudy", "+sweep=event_encoding", *TINY_DATA,
        f"tracking.uri=sqlite:///{root}/mlflow.db", f"cache_dir={root}/cache",
        "~sweep.params", f"+sweep.params={space}",  # replace the search space from the CLI
        *extra,
    ]


def _run(cmd, cwd, timeout=400):
    res = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, res.stderr[-3000:]
    return res


def _trials(root):
    return optuna.load_study(study_name="event_encoding", storage=f"sqlite:///{root}/optuna.db").trials


def test_two_workers_then_resume(tmp_path):
    _run(_study_cmd(tmp_path, "sweep.n_trials=3", "sweep.n_workers=2"), tmp_path)
    trials = _trials(tmp_path)
    assert len(trials) == 3 and all(t.state in (TrialState.COMPLETE, TrialState.PRUNED) for t in trials)
    c = MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    exp = c.get_experiment_by_name("study-event_encoding")
    runs = c.search_runs([exp.experiment_id])
    parents = [r for r in runs if r.data.tags.get("snnstudy.kind") == "study"]
    children = [r for r in runs if r.data.tags.get("snnstudy.kind") == "trial"]
    trained = [t.number for t in trials if st.DUPLICATE_ATTR not in t.user_attrs]  # the others reuse a result
    assert len(parents) == 1 and len(children) == len(trained) >= 1
    parent = parents[0].info.run_id
    assert {r.data.tags["mlflow.parentRunId"] for r in children} == {parent}
    assert sorted(int(r.data.tags["snnstudy.trial"]) for r in children) == trained
    assert {r.data.tags["snnstudy.state"] for r in children} <= {"complete", "pruned"}
    assert all(r.data.tags["snnstudy.study"] == "event_encoding" for r in children)
    assert "trials.csv" in {a.path for a in c.list_artifacts(parent)}

    res = _run(_study_cmd(tmp_path, "sweep.n_trials=4"), tmp_path)
    trials = _trials(tmp_path)
    assert [t.number for t in trials] == [0, 1, 2, 3]  # exactly one more; numbers go on
    assert "3/4 trials so far" in res.stdout + res.stderr  # resumed, not restarted
    runs = c.search_runs([exp.experiment_id])
    assert len([r for r in runs if r.data.tags.get("snnstudy.kind") == "study"]) == 1  # parent reused

    from snnstudy.report import write_report

    path = write_report("event_encoding", f"sqlite:///{tmp_path}/mlflow.db", tmp_path / "sweeps")
    text = path.read_text()
    assert "# Study `event_encoding`" in text and "trials: 4" in text and "## Best trial" in text
    assert text.count("\n| ") >= 5 and "optimization_history.png" in text  # one row per trial
    assert (path.parent / "optimization_history.png").exists() and (path.parent / "confusion_best.png").exists()
    trained = [t for t in trials if st.DUPLICATE_ATTR not in t.user_attrs]
    assert len([r for r in runs if r.data.tags.get("snnstudy.kind") == "trial"]) == len(trained)


def test_a_repeated_config_reuses_the_earlier_result(tmp_path):
    """A search space of one point: the first trial trains, the others reuse its result (same
    config and seed give the same numbers) instead of training again."""
    res = _run(_study_cmd(tmp_path, "sweep.n_trials=3", space="{encoding.dt_ms: 'choice(10)'}"), tmp_path)
    trials = _trials(tmp_path)
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 3
    assert st.DUPLICATE_ATTR not in trials[0].user_attrs
    assert [t.user_attrs[st.DUPLICATE_ATTR] for t in trials[1:]] == [0, 0]
    assert trials[1].values == trials[2].values == trials[0].values
    assert len({t.user_attrs[st.FINGERPRINT_ATTR] for t in trials}) == 1
    assert "(= trial 0, not re-run)" in res.stdout
    c = MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    runs = c.search_runs([c.get_experiment_by_name("study-event_encoding").experiment_id],
                         "tags.`snnstudy.kind` = 'trial'")
    assert [r.data.tags["snnstudy.trial"] for r in runs] == ["0"]
    # another config (here: more epochs) is another fingerprint: it trains
    _run(_study_cmd(tmp_path, "sweep.n_trials=4", "train.epochs=3", space="{encoding.dt_ms: 'choice(10)'}"),
         tmp_path)
    last = _trials(tmp_path)[3]
    assert st.DUPLICATE_ATTR not in last.user_attrs and last.user_attrs[st.FINGERPRINT_ATTR] != \
        trials[0].user_attrs[st.FINGERPRINT_ATTR]


def test_a_failing_trial_is_recorded_and_the_study_goes_on(tmp_path):
    cmd = _study_cmd(tmp_path, "sweep.n_trials=3", "sweep.sampler=grid",
                     space="{train.optimizer: 'choice(adam, rmsprop)', encoding.dt_ms: 'choice(10, 20)'}")
    _run(cmd, tmp_path)
    trials = _trials(tmp_path)
    failed = [t for t in trials if t.state == TrialState.FAIL]
    assert failed and all("rmsprop" in t.user_attrs["error"] for t in failed)
    assert any(t.state == TrialState.COMPLETE for t in trials) and len(trials) == 3
    # an unknown optimizer is a bad value: the trial stops before its MLflow run exists (a
    # failure inside a run is recorded there: tests/test_job.py::test_a_failing_run_is_recorded_as_failed)
    assert all("train.optimizer='rmsprop'" in t.user_attrs["error"] and st.RUN_ID_ATTR not in t.user_attrs
               for t in failed)


def test_killed_worker_loses_nothing(tmp_path):
    # no pruner: a pruned trial is finished but not complete, and which one the pruner stops depends on timing
    cmd = _study_cmd(tmp_path, "sweep.n_trials=3", "sweep.n_workers=2", "++sweep.heartbeat_s=1",
                     "++sweep.grace_s=4", "train.epochs=3", "sweep.pruner=none")
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    victim, deadline = None, time.time() + 240
    while victim is None and time.time() < deadline and proc.poll() is None:
        time.sleep(0.5)
        try:
            for t in _trials(tmp_path):
                if t.state == TrialState.RUNNING and "worker" in t.user_attrs and "mlflow_run_id" in t.user_attrs:
                    victim = t
                    break
        except Exception:  # the study does not exist yet
            continue
    assert victim is not None, "no running trial seen"
    os.kill(int(victim.user_attrs["worker"].rsplit(":", 1)[1]), signal.SIGKILL)
    out, err = proc.communicate(timeout=400)
    assert proc.returncode == 0, err[-3000:]
    trials = _trials(tmp_path)
    killed = next(t for t in trials if t.number == victim.number)
    assert killed.state == TrialState.FAIL and "error" not in killed.user_attrs
    retried = optuna.storages.RetryHeartbeatStaleTrialCallback.retried_trial_number
    retry = [t for t in trials if retried(t) == victim.number]
    assert len(retry) == 1 and retry[0].state == TrialState.COMPLETE and retry[0].params == victim.params
    assert len([t for t in trials if t.state == TrialState.COMPLETE]) == 3
    run = MlflowClient(f"sqlite:///{tmp_path}/mlflow.db").get_run(victim.user_attrs["mlflow_run_id"])
    assert run.info.status == "KILLED" and run.data.tags["snnstudy.state"] == "failed"


@pytest.mark.skipif(not os.environ.get("SNNSTUDY_TEST_POSTGRES"),
                    reason="set SNNSTUDY_TEST_POSTGRES=postgresql+psycopg2://user:pw@host/db (CI does)")
def test_postgres_storage_with_two_workers(tmp_path):
    url = os.environ["SNNSTUDY_TEST_POSTGRES"]
    name = f"pg{os.getpid()}"
    # no pruner: which of two parallel trials the pruner stops depends on timing
    res = _run(_study_cmd(tmp_path, "sweep.n_trials=2", "sweep.n_workers=2", f"sweep.storage={url}",
                          f"sweep.study_name={name}", "sweep.pruner=none"), tmp_path)
    study = optuna.load_study(study_name=name, storage=url)
    assert len(study.trials) == 2 and all(t.state == TrialState.COMPLETE for t in study.trials)
    password = url.split("://", 1)[1].split("@", 1)[0].split(":", 1)[1]
    assert password not in res.stdout + res.stderr
    c = MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    for r in c.search_runs([c.get_experiment_by_name("study-event_encoding").experiment_id]):
        assert all(password not in v for v in r.data.params.values())


@pytest.mark.parametrize("name", sorted(p.stem for p in (CONF_DIR / "sweep").glob("*.yaml")))
def test_every_shipped_sweep_composes(name):
    """Each shipped search space resolves option by option, and its sampler/pruner exist."""
    from omegaconf import OmegaConf

    from snnstudy.compose import compose

    cfg = compose([f"+sweep={name}"])
    sweep = OmegaConf.to_container(cfg.sweep, resolve=False)
    space = st.parse_space(sweep["params"])
    assert space, name
    st.validate_space(space, [f"+sweep={name}"])
    st.make_sampler(sweep, space, 0)
    st.make_pruner(sweep, int(cfg.train.epochs), len(st.objectives(sweep)))
    assert sweep["timeout_s"] <= 2700 and cfg.tracking.experiment == f"study-{name}"
    resolved = OmegaConf.to_container(compose([f"+sweep={name}", "sweep.storage=sqlite:///x.db"]).sweep, resolve=True)
    st.check_sweep(resolved, int(cfg.train.epochs))
    metrics = [m for m, _ in st.objectives(resolved)]
    assert metrics[0].startswith("val/") and not any(m.startswith("test/") for m in metrics)  # selected on val
    assert resolved["confirm_seeds"] >= 2 and resolved["max_epochs"] == cfg.train.epochs
    # multi-fidelity by default; Optuna cannot prune several objectives
    assert resolved["pruner"] == ("successive_halving" if len(resolved["objectives"]) == 1 else "none")
    # the default config is trial 0: it lies in every shipped space
    point, why = st.baseline_point(space, [f"+sweep={name}"])
    assert point is not None, why


def test_a_test_objective_is_refused_with_the_reason():
    with pytest.raises(ConfigError, match="validation split, never on test"):
        st.objectives({"objectives": [{"metric": "test/accuracy"}]})
    with pytest.raises(ConfigError, match="sweep.n_workers"):
        st.check_sweep({"n_trials": 2, "n_workers": "abc", "sampler": "tpe", "pruner": "none",
                        "objectives": [{"metric": "val/accuracy"}]}, 2)
    with pytest.raises(ConfigError, match="choose one of"):
        st.check_sweep({"n_trials": 2, "n_workers": 1, "sampler": "annealing", "pruner": "none",
                        "objectives": [{"metric": "val/accuracy"}]}, 2)


def test_baseline_point_is_the_default_config_and_none_outside_the_space():
    space = st.parse_space({"encoding.dt_ms": "choice(5, 10, 20)", "encoding.depth.min_change_mm": "int(interval(10, 80))",
                            "encoding": "choice(ttfs_linear, ttfs_log)", "neuron.threshold": "interval(0.5, 2.0)"})
    point, _ = st.baseline_point(space, ["arm=depth"])
    assert point == {"encoding.dt_ms": 10, "encoding.depth.min_change_mm": 30, "encoding": "ttfs_linear",
                     "neuron.threshold": 1.25}
    point, why = st.baseline_point(st.parse_space({"encoding.dt_ms": "choice(5, 20)"}), [])
    assert point is None and "encoding.dt_ms=10" in why


def test_an_extended_study_draws_new_points_while_a_fresh_one_repeats():
    """Invocation k of the same study seeds its samplers apart from invocation 0: a resumed study
    explores, and the same command from scratch draws the same trials."""
    space = st.parse_space({"x": "interval(0.0, 1.0)", "n": "int(interval(10, 80))"})
    sweep = {"sampler": "random", "seed": 0}

    def draws(study, invocation, n):
        study.sampler = st.make_sampler(sweep, space, worker=0, invocation=invocation)
        out = []
        for _ in range(n):
            t = study.ask()
            out.append(tuple(p.suggest(t) for p in space.values()))
            study.tell(t, 0.0)
        return out

    first = draws(optuna.create_study(), 0, 4)
    assert draws(optuna.create_study(), 0, 4) == first  # from scratch: the same trials
    study = optuna.create_study()
    draws(study, 0, 4)
    extended = draws(study, 1, 2)
    assert not set(extended) & set(first)  # the extension explores
    assert st.sampler_seed(0, 0, 1) != st.sampler_seed(0, 1, 0)  # workers of invocations differ


def test_smoke_studies_are_their_own_studies():
    from snnstudy.compose import compose

    cfg = compose(["+sweep=depth_encoding", "+debug=smoke"])
    assert st.study_name(cfg, {"name": "depth_encoding", "study_name": "depth_encoding"}) == "depth_encoding-smoke"
    cfg = compose(["+sweep=depth_encoding"])
    assert st.study_name(cfg, {"name": "depth_encoding", "study_name": "depth_encoding"}) == "depth_encoding"


def test_baseline_confirmation_best_config_and_a_changed_space_is_refused(tmp_path):
    """Trial 0 is the baseline; the best is re-trained with new seeds (confirm/* on the parent,
    child runs tagged with their seed); best_config.yaml trains through --config-dir; a resume
    with another search space stops, naming the difference."""
    from omegaconf import OmegaConf

    res = _run(_study_cmd(tmp_path, "sweep.n_trials=2", "sweep.confirm_seeds=2", "sweep.register_model=best-event",
                          space="{encoding.dt_ms: 'choice(10, 20)', encoding.event.accumulate: 'choice(binary, count)'}"),
               tmp_path)
    trials = _trials(tmp_path)
    assert trials[0].user_attrs[BASELINE_ATTR] is True
    assert trials[0].params == {"encoding.dt_ms": 10, "encoding.event.accumulate": "binary"}
    assert "selected on validation; test reported once" in res.stdout and "(baseline)" in res.stdout
    study = optuna.load_study(study_name="event_encoding", storage=f"sqlite:///{tmp_path}/optuna.db")
    assert study.metric_names == ["val/accuracy"]  # optuna-dashboard labels the objective
    c = MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    parent = c.get_run(study.user_attrs[PARENT_RUN_ATTR])
    for key in ("confirm/val/accuracy_mean", "confirm/val/accuracy_std", "confirm/test/accuracy_mean",
                "confirm/test/accuracy_std"):
        assert key in parent.data.metrics
    runs = c.search_runs([parent.info.experiment_id], "tags.`snnstudy.kind` = 'confirm'")
    assert sorted(r.data.tags["snnstudy.confirm"] for r in runs) == ["1", "2"]
    mean = sum(r.data.metrics["val/accuracy"] for r in runs) / 2
    assert abs(parent.data.metrics["confirm/val/accuracy_mean"] - mean) < 1e-9
    for t in trials:  # each trial's value is the last val/accuracy of its child run
        if "mlflow_run_id" in t.user_attrs and "duplicate_of" not in t.user_attrs:
            hist = c.get_metric_history(t.user_attrs["mlflow_run_id"], "val/accuracy")
            assert t.values[0] == hist[-1].value
            assert "test/accuracy" in c.get_run(t.user_attrs["mlflow_run_id"]).data.metrics
    (version,) = c.search_model_versions("name='best-event'")  # the confirmed best, registered
    assert version.run_id in {r.info.run_id for r in runs}
    assert "MLflow run: " + parent.info.run_id in res.stdout and "mlflow ui" in res.stdout
    best = Path(c.download_artifacts(parent.info.run_id, "best_config.yaml", str(tmp_path)))
    loaded = OmegaConf.load(best)
    best_trial = study.best_trial
    assert loaded.encoding.dt_ms == best_trial.params["encoding.dt_ms"] and "sweep" not in loaded
    shown = subprocess.run([sys.executable, "-m", "snnstudy", "--config-dir", str(best.parent), "--config-name",
                            "best_config", "--cfg", "job"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert shown.returncode == 0, shown.stderr[-2000:]
    assert f"dt_ms: {best_trial.params['encoding.dt_ms']}" in shown.stdout

    changed = subprocess.run(_study_cmd(tmp_path, "sweep.n_trials=3", space="{encoding.dt_ms: 'choice(10, 30)'}"),
                             cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert changed.returncode != 0
    assert "encoding.dt_ms: choice(10, 20) -> choice(10, 30)" in changed.stdout + changed.stderr
    assert len(_trials(tmp_path)) == 2


@pytest.mark.parametrize("stop", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_sigint_to_the_main_process_stops_everything_cleanly(tmp_path, stop):
    cmd = _study_cmd(tmp_path, "sweep.n_trials=4", "sweep.n_workers=2", "train.epochs=4")
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline, running = time.time() + 240, []
    while not running and time.time() < deadline and proc.poll() is None:
        time.sleep(0.5)
        try:
            running = [t for t in _trials(tmp_path) if t.state == TrialState.RUNNING and "mlflow_run_id" in t.user_attrs]
        except Exception:  # the study does not exist yet
            continue
    assert running, "no running trial seen"
    proc.send_signal(stop)
    t0 = time.time()
    out, err = proc.communicate(timeout=60)
    assert time.time() - t0 < 15 and proc.returncode == 130
    assert "Traceback" not in out + err and "Run the same command again to resume" in out
    trials = _trials(tmp_path)
    assert not [t for t in trials if t.state == TrialState.RUNNING]
    interrupted = [t for t in trials if t.user_attrs.get("interrupted")]
    queued = [t for t in trials if t.state == TrialState.WAITING]
    # each interrupted trial is queued to re-run with its params
    assert interrupted and sorted(str(t.system_attrs["fixed_params"]) for t in queued) == \
        sorted(str(t.params) for t in interrupted if t.params)
    c = MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    for e in c.search_experiments():
        assert all(r.info.status != "RUNNING" for r in c.search_runs([e.experiment_id]))


def test_two_invocations_started_together_share_one_study(tmp_path):
    """A fresh folder, two commands at once: neither crashes on store creation, and they work as
    extra workers drawing different points."""
    space = "{encoding.dt_ms: 'choice(10, 20, 30)', encoding.sample_ms: 'choice(200, 250, 300)'}"
    cmd = _study_cmd(tmp_path, "sweep.n_trials=4", "sweep.sampler=random", "sweep.pruner=none", space=space)
    procs = [subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    for p in procs:
        out, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-3000:]
    trials = _trials(tmp_path)
    assert len(trials) == 4 and len({t.number for t in trials}) == 4
    assert len({tuple(sorted(t.params.items())) for t in trials}) >= 3
    assert sum(bool(t.user_attrs.get(BASELINE_ATTR)) for t in trials) == 1


def test_the_readme_sweep_params_example_runs_in_smoke_form(tmp_path):
    """The README's search space given on the command line (issue: its quoting once broke) runs a
    real trial, with tiny data, and the trial's params are the command line's. A grid of 2 points
    under sweep.n_trials=3 ends after its 2 points (Optuna's grid sampler would call study.stop()
    outside optimize() and crash the ask/tell loop)."""
    sys.path.insert(0, str(Path(__file__).parent))
    from test_config import _readme_commands

    (example,) = [c for c in _readme_commands() if any(w.startswith("+sweep.params=") for w in c)]
    cmd = [sys.executable, "-m", "snnstudy", *example, "+debug=smoke", *TINY_DATA, "train.epochs=1",
           "sweep.n_trials=3", "sweep.confirm_seeds=0", "sweep.sampler=grid", "sweep.pruner=none",
           f"tracking.uri=sqlite:///{tmp_path}/mlflow.db", f"cache_dir={tmp_path}/cache"]
    res = _run(cmd, tmp_path)
    assert "the grid's 2 points are all tried" in res.stdout + res.stderr
    study = optuna.load_study(study_name="topology-smoke", storage=f"sqlite:///{tmp_path}/optuna.db")
    assert [t.state for t in study.trials] == [TrialState.COMPLETE] * 2
    assert sorted(t.params["topology.dense"] for t in study.trials) == [128, 256]
    assert all(set(t.params) == {"topology.dense"} for t in study.trials)
