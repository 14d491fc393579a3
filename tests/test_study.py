"""Studies: the sweep grammar, validation, workers, resume, failures, killed workers."""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import optuna
import pytest
from conftest import TINY_DATA
from mlflow.tracking import MlflowClient
from optuna.trial import TrialState

from snnstudy import CONF_DIR
from snnstudy import study as st
from snnstudy.errors import ConfigError
from snnstudy.records import BASELINE_ATTR, DUPLICATE_ATTR, FINGERPRINT_ATTR, PARENT_RUN_ATTR, RUN_ID_ATTR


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
        "sweep.confirm_seeds=1",  # one seed x 2 folds x 2 configs: the verdict's own test sets more
        # one worker unless a test asks for more (the shipped sweep runs two)
        *([] if any(e.startswith("sweep.n_workers=") for e in extra) else ["sweep.n_workers=1"]),
        *extra,
    ]


def _run(cmd, cwd, timeout=400):
    res = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, res.stderr[-3000:]
    return res


def _trials(root):
    return optuna.load_study(study_name="event_encoding", storage=f"sqlite:///{root}/optuna.db").trials


def test_two_workers_then_resume(tmp_path):
    first = _run(_study_cmd(tmp_path, "sweep.n_trials=3", "sweep.n_workers=2"), tmp_path)
    trials = _trials(tmp_path)
    assert len(trials) == 3 and all(t.state in (TrialState.COMPLETE, TrialState.PRUNED) for t in trials)
    c = MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    exp = c.get_experiment_by_name("study-event_encoding")
    runs = c.search_runs([exp.experiment_id])
    parents = [r for r in runs if r.data.tags.get("snnstudy.kind") == "study"]
    children = [r for r in runs if r.data.tags.get("snnstudy.kind") == "trial"]
    trained = [t.number for t in trials if DUPLICATE_ATTR not in t.user_attrs]  # the others reuse a result
    pruned = {t.number for t in trials if t.state == TrialState.PRUNED}  # their fold 0 only
    assert len(parents) == 1 and len(trained) >= 1
    parent = parents[0].info.run_id
    assert {r.data.tags["mlflow.parentRunId"] for r in children} == {parent}
    assert sorted((int(r.data.tags["snnstudy.trial"]), r.data.tags["snnstudy.fold"]) for r in children) == sorted(
        (n, f) for n in trained for f in (["0"] if n in pruned else ["0", "1"]))  # one run per subject fold
    assert {r.data.tags["snnstudy.state"] for r in children} <= {"complete", "pruned"}
    assert all(r.data.tags["snnstudy.study"] == "event_encoding" for r in children)
    assert "trials.csv" in {a.path for a in c.list_artifacts(parent)}
    assert "search's best (its own run, before confirmation): trial " in first.stdout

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
    trained = [t for t in trials if DUPLICATE_ATTR not in t.user_attrs]
    assert len([r for r in runs if r.data.tags.get("snnstudy.kind") == "trial"]) == sum(
        1 if t.state == TrialState.PRUNED else 2 for t in trained)


def test_a_repeated_config_reuses_the_earlier_result(tmp_path):
    """A search space of one point: the first trial trains, the others reuse its result (same
    config and seed give the same numbers) instead of training again."""
    res = _run(_study_cmd(tmp_path, "sweep.n_trials=3", space="{encoding.dt_ms: 'choice(10)'}"), tmp_path)
    trials = _trials(tmp_path)
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 3
    assert DUPLICATE_ATTR not in trials[0].user_attrs
    assert [t.user_attrs[DUPLICATE_ATTR] for t in trials[1:]] == [0, 0]
    assert trials[1].values == trials[2].values == trials[0].values
    assert len({t.user_attrs[FINGERPRINT_ATTR] for t in trials}) == 1
    assert "(= trial 0, not re-run)" in res.stdout
    c = MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    runs = c.search_runs([c.get_experiment_by_name("study-event_encoding").experiment_id],
                         "tags.`snnstudy.kind` = 'trial'")
    assert sorted((r.data.tags["snnstudy.trial"], r.data.tags["snnstudy.fold"]) for r in runs) == [("0", "0"), ("0", "1")]
    # another config (here: more epochs) is another fingerprint: it trains
    _run(_study_cmd(tmp_path, "sweep.n_trials=4", "train.epochs=3", space="{encoding.dt_ms: 'choice(10)'}"),
         tmp_path)
    last = _trials(tmp_path)[3]
    assert DUPLICATE_ATTR not in last.user_attrs and last.user_attrs[FINGERPRINT_ATTR] != \
        trials[0].user_attrs[FINGERPRINT_ATTR]


def test_a_failing_trial_is_recorded_and_the_study_goes_on(tmp_path):
    """An input of 4x4 is a valid size, but too small for the topology's pools: a point that fails
    only in its trial (the space check refuses values bad on their own, see the next test)."""
    cmd = _study_cmd(tmp_path, "sweep.n_trials=3", "sweep.sampler=grid",
                     space="{encoding.event.size: 'choice([32,32], [4,4])', encoding.dt_ms: 'choice(10, 20)'}")
    _run(cmd, tmp_path)
    trials = _trials(tmp_path)
    failed = [t for t in trials if t.state == TrialState.FAIL]
    assert failed and all(t.params["encoding.event.size"] == "[4,4]" for t in failed)
    assert any(t.state == TrialState.COMPLETE for t in trials) and len(trials) == 3
    # a bad value: the trial stops before its MLflow run exists (a failure inside a run is
    # recorded there: tests/test_job.py::test_a_failing_run_is_recorded_as_failed)
    assert all("topology.pool1=2: leaves a zero-size map" in t.user_attrs["error"] and RUN_ID_ATTR not in
               t.user_attrs for t in failed)


def test_a_space_value_refused_on_its_own_stops_the_study_before_any_trial(tmp_path):
    res = subprocess.run(_study_cmd(tmp_path, "sweep.n_trials=3", space="{train.optimizer: 'choice(adam, rmsprop)'}"),
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and not (tmp_path / "optuna.db").exists()
    assert res.stderr.strip().splitlines()[-1] == ("error: sweep.params.train.optimizer='rmsprop': unknown optimizer; "
                                                   "choose one of ['adam', 'adamw', 'sgd'] (or load one from outside the package as "
                                                   "my_pkg.my_module:rmsprop)")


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


def test_workers_of_a_killed_main_process_stop_and_start_nothing(tmp_path):
    """SIGKILL the main process of a 2-worker study: its workers are told (parent-death signal),
    fail and re-queue their trials, and exit; no trial starts after the kill."""
    import datetime as dt

    cmd = _study_cmd(tmp_path, "sweep.n_trials=8", "sweep.n_workers=2", "train.epochs=3", "sweep.pruner=none",
                     "++sweep.oversubscribe=true")
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    workers, deadline = set(), time.time() + 240
    while len(workers) < 2 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.5)
        try:
            workers = {int(t.user_attrs["worker"].rsplit(":", 1)[1]) for t in _trials(tmp_path)
                       if t.state == TrialState.RUNNING and "mlflow_run_id" in t.user_attrs}  # training
        except Exception:  # the study does not exist yet
            continue
    assert len(workers) == 2, "no two running trials seen"
    killed_at = dt.datetime.now()
    proc.kill()
    t_kill = time.monotonic()
    # the workers hold its pipes: they close when the workers exit (this once took over 30 s on a
    # loaded machine, so the limit is the one stated below, checked by the clock)
    proc.communicate(timeout=120)
    assert time.monotonic() - t_kill < 60, "a worker outlived its main process by 60 s"

    def alive(pid):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return Path(f"/proc/{pid}").exists() and "zombie" not in Path(f"/proc/{pid}/status").read_text()

    deadline = time.time() + 60
    while any(alive(p) for p in workers) and time.time() < deadline:
        time.sleep(0.5)
    assert not any(alive(p) for p in workers), "a worker outlived its main process by 60 s"
    trials = _trials(tmp_path)
    assert not [t.number for t in trials if t.datetime_start and t.datetime_start > killed_at]
    assert not [t.number for t in trials if t.state == TrialState.RUNNING]
    waiting = [t for t in trials if t.state == TrialState.WAITING]  # their trials are queued to re-run
    assert len(waiting) == 2 and sum(bool(t.user_attrs.get(BASELINE_ATTR)) for t in waiting) == 1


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
    assert resolved["confirm_seeds"] >= 3 and resolved["max_epochs"] == cfg.train.epochs
    assert resolved["cv_folds"] is not None and resolved["confirm_top_k"] >= 1  # subject folds, like against like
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
    with pytest.raises(ConfigError, match=r"sweep\.n_trails=2: unknown key"):  # a typo would be ignored
        st.check_sweep({"n_trails": 2, "n_workers": 1, "sampler": "tpe", "pruner": "none",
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


def test_a_planted_difference_is_improved_like_against_like(tmp_path):
    """Subject folds, confirmation and verdict end to end. The baseline (trial 0, the default
    config) is planted to be useless: a threshold of 1000 never spikes, so it always answers the
    first class. The other point of the grid learns. Both are re-trained with the same new seeds
    on the same folds; the paired interval calls the difference "improved", and the parent run
    carries the verdict. best_config.yaml is the winner's and trains through --config-dir; the
    winner is registered; a resume with another search space stops, naming the difference."""
    from omegaconf import OmegaConf

    res = _run(_study_cmd(tmp_path, "sweep.n_trials=3", "sweep.sampler=grid", "sweep.pruner=none",
                          "sweep.confirm_seeds=2", "sweep.register_model=best-event", "neuron.threshold=1000",
                          "data.trials=5", "train.epochs=3", space="{neuron.threshold: 'choice(1000, 1.25)'}"),
               tmp_path)
    trials = _trials(tmp_path)
    assert trials[0].user_attrs[BASELINE_ATTR] is True and trials[0].params == {"neuron.threshold": 1000}
    assert len(trials) == 2  # the grid's two points: the baseline's point is not drawn again
    assert "selected on validation; test reported once" in res.stdout and "(baseline)" in res.stdout
    study = optuna.load_study(study_name="event_encoding", storage=f"sqlite:///{tmp_path}/optuna.db")
    assert study.metric_names == ["val/accuracy"]  # optuna-dashboard labels the objective
    assert study.user_attrs["subject_folds"] == [[0], [1]]  # the training subjects; test subject 2 in none
    c = MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    parent = c.get_run(study.user_attrs[PARENT_RUN_ATTR])
    best = next(t for t in trials if t.params == {"neuron.threshold": 1.25} and DUPLICATE_ATTR not in t.user_attrs)

    # every trial trained one run per fold; its value pools the folds' validation recordings
    folds = c.search_runs([parent.info.experiment_id], f"tags.`snnstudy.kind` = 'trial' and tags.`snnstudy.trial` = "
                                                       f"'{best.number}'")
    assert sorted(r.data.tags["snnstudy.fold"] for r in folds) == ["0", "1"]
    assert best.values[0] == pytest.approx(np.mean([r.data.metrics["val/accuracy"] for r in folds]))  # equal folds

    # like against like: the baseline's confirmation runs have the best's seeds and folds
    runs = c.search_runs([parent.info.experiment_id], "tags.`snnstudy.kind` = 'confirm'")
    design = {}
    for r in runs:
        design.setdefault(r.data.tags["snnstudy.trial"], set()).add((r.data.tags["snnstudy.confirm"],
                                                                     r.data.tags["snnstudy.fold"]))
    assert design == {"0": {("1", "0"), ("1", "1"), ("2", "0"), ("2", "1")}, str(best.number): design["0"]}
    assert all(r.data.tags.get("snnstudy.baseline") == "true" for r in runs if r.data.tags["snnstudy.trial"] == "0")
    assert all("predictions.csv" in {a.path for a in c.list_artifacts(r.info.run_id)} for r in runs)

    # the verdict, on the parent
    m, tags = parent.data.metrics, parent.data.tags
    assert tags["snnstudy.verdict"] == "improved", tags.get("snnstudy.verdict.text")
    assert m["verdict/val/ci_low"] > 0 and m["verdict/val/ci_low"] <= m["verdict/val/delta_mean"] <= m["verdict/val/ci_high"]
    for key in ("verdict/test/delta_mean", "verdict/test/ci_low", "verdict/test/ci_high", "verdict/val/detectable",
                "confirm/val/accuracy_mean", "confirm/baseline/val/accuracy_mean", "confirm/test/accuracy_std"):
        assert key in m
    assert m["confirm/baseline/val/accuracy_mean"] == pytest.approx(1 / 3)  # it never spikes: always class 0
    assert m["verdict/val/delta_mean"] == pytest.approx(m["confirm/val/accuracy_mean"] - 1 / 3)
    assert "bootstrap" in tags["snnstudy.verdict.method"]
    ended = [line for line in res.stderr.splitlines() if "event_encoding: confirmation: " in line]
    assert len(ended) == len(runs) == 8, res.stderr[-3000:]  # a line as each confirmation run ends
    assert ended[-1].split("confirmation: ")[1].startswith("8/8 run") and "left" in ended[0] and "left" not in ended[-1]
    assert all(re.search(r"last=(baseline|#\d+) seed \d fold \d val/accuracy \d\.\d{3}$", e) for e in ended)
    summary = res.stdout[res.stdout.index("study event_encoding done"):]
    assert summary.splitlines()[1].strip().startswith(f"verdict: trial {best.number} beats the baseline by +")

    (version,) = c.search_model_versions("name='best-event'")  # the kept config, registered
    assert version.run_id in {r.info.run_id for r in runs if r.data.tags["snnstudy.trial"] == str(best.number)}
    assert "MLflow run: " + parent.info.run_id in res.stdout and "mlflow ui" in res.stdout
    path = Path(c.download_artifacts(parent.info.run_id, "best_config.yaml", str(tmp_path)))
    loaded = OmegaConf.load(path)
    assert loaded.neuron.threshold == 1.25 and "sweep" not in loaded
    shown = subprocess.run([sys.executable, "-m", "snnstudy", "--config-dir", str(path.parent), "--config-name",
                            "best_config", "--cfg", "job"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert shown.returncode == 0, shown.stderr[-2000:]
    assert "threshold: 1.25" in shown.stdout

    elsewhere = tmp_path / "elsewhere"  # +best_of=NAME trains the kept config by the study's name, from any folder
    elsewhere.mkdir()
    trained = subprocess.run([sys.executable, "-m", "snnstudy", "+best_of=event_encoding", "train.epochs=1",
                              f"tracking.uri=sqlite:///{tmp_path}/mlflow.db", f"cache_dir={tmp_path}/cache"],
                             cwd=elsewhere, capture_output=True, text=True, timeout=300)
    assert trained.returncode == 0, trained.stderr[-2000:]
    (run,) = c.search_runs([parent.info.experiment_id], "tags.`snnstudy.best_of` = 'event_encoding'")
    assert run.data.tags["mlflow.runName"] == "best of event_encoding" and run.data.params["neuron.threshold"] == "1.25"
    assert "run 'best of event_encoding' finished" in trained.stdout

    from snnstudy.report import write_report

    text = write_report("event_encoding", f"sqlite:///{tmp_path}/mlflow.db", tmp_path / "sweeps").read_text()
    answer = text[text.index("## The answer"):]
    assert answer.split("\n")[2].startswith("**Verdict: improved.** Trial")  # the verdict leads
    assert "smallest difference this design detects" in answer and "| baseline (trial 0) | 1 | 0 |" in answer

    changed = subprocess.run(_study_cmd(tmp_path, "sweep.n_trials=4", space="{neuron.threshold: 'choice(1000, 2)'}"),
                             cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert changed.returncode != 0
    assert "neuron.threshold: choice(1000, 1.25) -> choice(1000, 2)" in changed.stdout + changed.stderr
    assert len(_trials(tmp_path)) == 2  # the refused resume added none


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
    c = MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    confirms = c.search_runs([c.get_experiment_by_name("study-event_encoding").experiment_id],
                             "tags.`snnstudy.kind` = 'confirm'")
    design = [(r.data.tags["snnstudy.trial"], r.data.tags["snnstudy.confirm"], r.data.tags["snnstudy.fold"])
              for r in confirms]
    assert design and len(design) == len(set(design))  # one set of confirmation runs: the other invocation reused it


def test_the_readme_sweep_params_example_runs_in_smoke_form(tmp_path):
    """The README's search space given on the command line (issue: its quoting once broke) runs a
    real trial, with tiny data, and the trial's params are the command line's. A grid of 2 points
    under sweep.n_trials=3 ends after its 2 points (Optuna's grid sampler would call study.stop()
    outside optimize() and crash the ask/tell loop)."""
    sys.path.insert(0, str(Path(__file__).parent))
    from test_config import _readme_commands

    examples = [c for c in _readme_commands() if any(w.startswith("+sweep.params=") for w in c)]
    example = examples[0]  # the README's (docs/studies.md repeats it)
    assert all(e == example for e in examples)
    cmd = [sys.executable, "-m", "snnstudy", *example, "+debug=smoke", *TINY_DATA, "train.epochs=1",
           "sweep.n_trials=3", "sweep.confirm_seeds=0", "sweep.sampler=grid", "sweep.pruner=none",
           "sweep.n_workers=1",  # one worker asks for the third point (two may both run before the grid is seen full)
           f"tracking.uri=sqlite:///{tmp_path}/mlflow.db", f"cache_dir={tmp_path}/cache"]
    res = _run(cmd, tmp_path)
    assert "the grid's 2 points are all tried" in res.stdout + res.stderr
    study = optuna.load_study(study_name="topology-smoke", storage=f"sqlite:///{tmp_path}/optuna.db")
    assert [t.state for t in study.trials] == [TrialState.COMPLETE] * 2
    assert sorted(t.params["topology.dense"] for t in study.trials) == [128, 256]
    assert all(set(t.params) == {"topology.dense"} for t in study.trials)


def test_an_interrupted_baseline_is_queued_again_even_before_it_drew_its_params():
    """Stopped between ask and its first suggest (a kill just as it starts), the baseline would
    otherwise be failed without a re-run, and the study would lose it for good."""
    study = optuna.create_study()
    study.enqueue_trial({"x": 1.0}, user_attrs={BASELINE_ATTR: True})
    trial = study.ask()
    assert trial.params == {}
    st._requeue(study, trial)
    (waiting,) = study.get_trials(states=(TrialState.WAITING,))
    assert waiting.system_attrs["fixed_params"] == {"x": 1.0} and waiting.user_attrs[BASELINE_ATTR] is True
    other = optuna.create_study()
    st._requeue(other, other.ask())  # one that never drew a point: failed, nothing to re-run (it does not count)
    assert [t.state for t in other.trials] == [TrialState.FAIL] and st.counted(other) == (0, 0)


def test_a_grid_shared_by_workers_tries_each_point_once_baseline_included():
    """Each worker's grid sampler used to shuffle the grid with its own seed, so the same grid id
    named different points in two workers (a SLURM study ran 2 of 4 points twice); and a grid id
    could repeat the queued baseline's point."""
    space = st.parse_space({"a": "choice(1, 2)", "b": "choice(10, 20)"})
    sweep = {"sampler": "grid", "seed": 0}
    study = optuna.create_study()
    study.enqueue_trial({"a": 1, "b": 10}, user_attrs={BASELINE_ATTR: True})
    samplers = [st.make_sampler(sweep, space, worker=w) for w in (0, 1)]
    points = []
    for i in range(4):
        study.sampler = samplers[i % 2]
        assert not study.sampler.is_exhausted(study)
        t = study.ask()
        points.append(tuple(int(p.suggest(t)) for p in space.values()))
        if i % 2:  # a worker's trial still running while the other asks
            study.tell(t, 0.0)
        else:
            running = t
            continue
        study.tell(running, 0.0)
    assert sorted(points) == [(1, 10), (1, 20), (2, 10), (2, 20)]
    assert all(s.is_exhausted(study) for s in samplers)


def test_a_trial_whose_worker_died_before_its_first_beat_is_failed_and_rerun(tmp_path):
    """CI once hung 400 s: the store went down between a trial's ask and its first heartbeat, and
    Optuna never fails a RUNNING trial without one, so the resumed study waited on it for ever."""
    from snnstudy.study.storage import fail_stale

    url = f"sqlite:///{tmp_path}/o.db"
    study = optuna.create_study(study_name="s", storage=st.make_storage(url, 1, 1))
    orphan = study.ask({"x": optuna.distributions.FloatDistribution(0, 1)})  # no beat: its worker "died"
    optuna.storages.fail_stale_trials(study)
    time.sleep(2.2)
    optuna.storages.fail_stale_trials(study)
    assert study.trials[orphan.number].state == TrialState.RUNNING  # Optuna alone: waits for ever
    fail_stale(study)  # gives it the beat its worker never sent
    assert study.trials[orphan.number].state == TrialState.RUNNING  # a live worker's trial is not failed at once
    time.sleep(2.2)
    fail_stale(study)
    trials = study.trials
    assert trials[orphan.number].state == TrialState.FAIL
    assert [t.state for t in trials[orphan.number + 1:]] == [TrialState.WAITING]  # its re-run, same params
    assert trials[-1].params == orphan.params or trials[-1].system_attrs.get("fixed_params") == orphan.params


def test_a_worker_stopped_inside_a_runs_creation_ends_that_run(tmp_path, monkeypatch):
    """scancel (SIGTERM) can land after the tracking server made a trial's run but before its
    reply came back: no clean-up of that run follows, and a SLURM task on another node has nobody
    else to end it (a CI run once found such a run still RUNNING). The worker ends its own runs
    still RUNNING before it exits, and leaves another process's alone."""
    from snnstudy import tracking
    from snnstudy.records import PARENT_TAG, PROCESS_TAG
    from snnstudy.study import workers

    uri, storage = f"sqlite:///{tmp_path}/mlflow.db", f"sqlite:///{tmp_path}/optuna.db"
    c = MlflowClient(uri)
    exp = c.create_experiment("stopped")
    parent = c.create_run(exp).info.run_id
    other = c.create_run(exp, tags={PARENT_TAG: parent, PROCESS_TAG: tracking.process_label(os.getppid())})
    optuna.create_study(study_name="s", storage=storage)
    made = []

    def stopped_inside_creation(spec, space, study, trial):
        for p in space.values():
            p.suggest(trial)
        made.append(c.create_run(exp, tags={PARENT_TAG: parent, PROCESS_TAG: tracking.process_label()}).info.run_id)
        raise KeyboardInterrupt  # the reply of create_run never reached the caller

    monkeypatch.setattr(workers, "_run_trial", stopped_inside_creation)
    spec = workers.WorkerSpec(study_name="s", storage=storage, params={"a": "choice(1, 2)"}, base_overrides=[],
                              objectives=[("val/accuracy", "maximize")], n_trials=1, timeout_s=None,
                              sweep={"sampler": "random", "pruner": "none", "seed": 0}, epochs=1,
                              parent_run_id=parent, tracking={"uri": uri}, output_dir=str(tmp_path),
                              lock_path=str(tmp_path / "lock"))
    with pytest.raises(KeyboardInterrupt):
        workers.worker_loop(spec)
    assert c.get_run(made[0]).info.status == "KILLED"
    assert c.get_run(other.info.run_id).info.status == "RUNNING"  # a live process's run is its own to end
    trials = optuna.load_study(study_name="s", storage=storage).trials
    cut, queued = trials  # and the trial is failed and queued to re-run with its point
    assert cut.state == TrialState.FAIL and queued.state == TrialState.WAITING
    assert queued.system_attrs["fixed_params"] == cut.params and cut.params
