"""The paper pipeline: config values, linked runs, resume, seeds, missing downloads."""

import json

import pytest
from conftest import TINY_DATA, run_cli
from hydra import compose, initialize_config_dir
from mlflow.tracking import MlflowClient

from snnstudy import CONF_DIR

FAST = [o for o in TINY_DATA if not o.startswith("train.epochs")] + [
    "neuron.mode=float", "pipeline.epochs.event=1", "pipeline.epochs.depth=1", "pipeline.epochs.fusion=1",
]


def _paper(*extra):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides=["+experiment=paper", *extra])


def test_paper_config_states_the_papers_values():
    cfg = _paper()
    e, n, t = cfg.encoding, cfg.neuron, cfg.train
    assert (e.depth.transform, e.depth.polarity, e.depth.window_ms) == ("linear", "frame_difference", None)
    assert (e.dt_ms, e.sample_ms) == (1, 2000)
    assert (n.threshold, n.voltage_decay, n.current_decay, n.dropout, n.norm) == (1.25, 0.3, 1.0, 0.1, "mean_only")
    assert t.lr == 0.05 and dict(cfg.pipeline.epochs) == {"event": 100, "depth": 100, "fusion": 200}
    assert cfg.data.name == "per_arm" and cfg.data.event.sources[0].name == "dvs_gesture"
    # the embedded dataset swaps in cleanly, and smoke shrinks every arm
    cfg = _paper("data=synthetic", "+debug=smoke")
    assert cfg.data.name == "synthetic" and cfg.data.duration_ms == 600
    assert dict(cfg.pipeline.epochs) == {"event": 2, "depth": 2, "fusion": 2}


def test_missing_downloads_are_named(tmp_path):
    res = run_cli(["+experiment=paper", f"cache_dir={tmp_path}/cache"], tmp_path, {"SNNSTUDY_DATA_ROOT": ""})
    assert res.returncode == 2 and "error: data.root=None: data=" in res.stderr and "DvsGesture" in res.stderr
    assert "Traceback" not in res.stderr  # one line
    (tmp_path / "DvsGesture").mkdir()
    res = run_cli(["+experiment=paper", f"data.root={tmp_path}"], tmp_path)
    assert res.returncode == 2 and f"missing {tmp_path}/bags/" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "mlflow.db").exists()  # nothing started


def _runs(root):
    c = MlflowClient(f"sqlite:///{root}/mlflow.db")
    exp = c.get_experiment_by_name("paper")
    runs = c.search_runs([exp.experiment_id], max_results=1000)
    parents = [r for r in runs if r.data.tags.get("snnstudy.kind") == "pipeline"]
    children = [r for r in runs if r.data.tags.get("snnstudy.kind") == "run"]
    return c, parents, children


def test_pipeline_links_resumes_and_repeats_seeds(tmp_path):
    args = ["+experiment=paper", "data=synthetic", *FAST, f"cache_dir={tmp_path}/cache"]
    res = run_cli(args, tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    c, parents, children = _runs(tmp_path)
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    parent = parents[0].info.run_id
    by_arm = {r.data.tags["snnstudy.arm"]: r for r in children}
    assert sorted(by_arm) == ["depth", "event", "fusion"]
    assert {r.data.tags["mlflow.parentRunId"] for r in children} == {parent}
    fusion = by_arm["fusion"].data.tags
    assert fusion["snnstudy.init.event"] == by_arm["event"].info.run_id
    assert fusion["snnstudy.init.depth"] == by_arm["depth"].info.run_id
    assert "snnstudy.commit" in fusion and "snnstudy.machine" in fusion
    ending = res.stdout[res.stdout.index("pipeline paper done (1 seed(s) x event, depth, fusion)"):]
    assert f"MLflow run: {parent}" in ending and "outputs:    " in ending and "mlflow ui" in ending
    assert "python -m snnstudy.report paper" in ending

    # interrupted: the fusion run never finished -> the same command trains only fusion again
    c.set_terminated(by_arm["fusion"].info.run_id, "FAILED")
    res = run_cli(args, tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    logs = res.stdout + res.stderr
    assert "seed 0 event arm already finished" in logs and "seed 0 depth arm already finished" in logs
    c, parents, children = _runs(tmp_path)
    assert len(parents) == 1 and len(children) == 4
    assert sorted(r.data.tags["snnstudy.arm"] for r in children) == ["depth", "event", "fusion", "fusion"]

    # a second seed adds one run per arm; the summary is over both
    res = run_cli([*args, "pipeline.seeds=[0,1]"], tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    c, parents, children = _runs(tmp_path)
    assert len(parents) == 1 and len(children) == 7
    assert sorted(r.data.tags["snnstudy.seed"] for r in children if r.info.status == "FINISHED") == ["0"] * 3 + ["1"] * 3
    summary = json.loads(c.download_artifacts(parent, "summary.json", str(tmp_path)) and
                         (tmp_path / "summary.json").read_text())
    assert summary["event"]["test/accuracy"]["n"] == 2 and len(summary["fusion"]["runs"]) == 2
    assert summary["event"]["val/accuracy"]["n"] == 2 and "val acc" in res.stdout
    assert c.get_run(parent).data.tags["snnstudy.command"].endswith("pipeline.seeds=[0,1]")  # the latest
    m = c.get_run(parent).data.metrics
    accs = [r.data.metrics["test/accuracy"] for r in children
            if r.data.tags["snnstudy.arm"] == "depth" and r.info.status == "FINISHED"]
    assert m["depth/test_accuracy_mean"] == pytest.approx(sum(accs) / 2)

    # the report is redrawn from these records alone
    from snnstudy.report import write_report

    path = write_report("paper", f"sqlite:///{tmp_path}/mlflow.db", tmp_path / "sweeps")
    text = path.read_text()
    assert path == tmp_path / "sweeps" / "paper" / "REPORT.md"
    for fig in ("accuracy_per_epoch.png", "confusion_best.png", "execution_time.png"):
        assert (path.parent / fig).stat().st_size > 10_000 and f"]({fig})" in text
    assert "| core | event |" not in text and "| fusion | 2 |" in text and "91.5%" in text  # beside the paper
    mean = 100 * m["event/test_accuracy_mean"]
    event_row = text.split("| event | 2 |")[1].split("\n")[0]
    assert f"{mean:.1f} ± " in event_row
    # validation beside test; the best run is picked on validation, never on test
    finished = [r for r in children if r.info.status == "FINISHED"]
    vals = [r.data.metrics["val/accuracy"] for r in finished if r.data.tags["snnstudy.arm"] == "event"]
    cells = [c.strip() for c in event_row.split("|")]  # train, val, test, then the paper's
    assert cells[1].startswith(f"{100 * sum(vals) / 2:.1f} ± "), event_row
    shown = text.split("best run (highest final validation accuracy) (")[1].split("`")[1]
    assert c.get_run(shown).data.metrics["val/accuracy"] == max(r.data.metrics["val/accuracy"] for r in finished)
    assert "+experiment=paper data=synthetic" in text and "- commit: " in text and "- machine: " in text
    # every execution-time figure names its engine; fusion has no event-driven form
    rows = [line for line in text.splitlines() if line.startswith(("| event | ", "| depth | ", "| fusion | "))]
    for arm in ("event", "depth", "fusion"):
        assert any(r.startswith(f"| {arm} | dense float model (torch) |") for r in rows)
    for arm in ("event", "depth"):
        assert any(r.startswith(f"| {arm} | event-driven exact engine (") for r in rows)
    assert not any(r.startswith("| fusion | event-driven") for r in rows)
    assert "ms/sample (event engine)" in text



def test_fingerprint_separates_recipes_not_seeds_or_places():
    from snnstudy.pipeline import fingerprint

    base = fingerprint(_paper("data=synthetic"))
    assert fingerprint(_paper("data=synthetic", "pipeline.seeds=[0,1,2]", "tracking.experiment=x")) == base
    assert fingerprint(_paper("data=synthetic", "train.lr=0.02")) != base
    assert fingerprint(_paper("data=synthetic", "pipeline.epochs.fusion=3")) != base


def test_the_pipeline_settings_are_checked_before_any_run():
    """Each a one-line ConfigError naming the key: an unknown arm, an arm before those it starts
    from, an arm without epochs, seeds given twice."""
    from snnstudy.errors import ConfigError
    from snnstudy.pipeline import _check

    good = {"arms": ["event", "depth", "fusion"], "epochs": {"event": 1, "depth": 1, "fusion": 1}, "seeds": [0, 1]}
    assert _check(good) == ["event", "depth", "fusion"]
    for change, key in [({"arms": ["event", "audio"]}, r"arm\.name='audio'"),
                        ({"arms": ["event", "fusion", "depth"]}, r"pipeline\.arms=.*fusion starts from the depth"),
                        ({"arms": []}, r"pipeline\.arms=\[\]"),
                        ({"epochs": {"event": 1, "depth": 0, "fusion": 1}}, r"pipeline\.epochs\.depth=0"),
                        ({"seeds": [3, 3]}, r"pipeline\.seeds=\[3, 3\]")]:
        with pytest.raises(ConfigError, match=key):
            _check({**good, **change})
