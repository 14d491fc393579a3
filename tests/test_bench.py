"""``python -m snnstudy.bench`` (the command issue reports measure with) runs its cases in workers
of ``snnstudy.model.bench``."""

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_bench_command_prints_one_json_line_per_case():
    """With the vector level and CPU on every line, and synaptic operations on the event lines
    (an event list is one sample: no batch-2 line for it)."""
    from snnstudy import cbuild

    cmd = [sys.executable, "-m", "snnstudy.bench", "--cases", "infer:1:20,infer:2:10", "--modes", "event,event_list",
           "--no-ref", "--repeats", "1", "--warmup", "0", "--threads", "1", "--isa", "all"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=os.environ.copy(), timeout=600)
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    levels = cbuild.cpu_isa_levels()
    expected = ([("infer", m, lv, 1, 20) for m in ("event", "event_list") for lv in levels]
                + [("infer", "event", lv, 2, 10) for lv in levels])
    assert [(r["case"], r["mode"], r["isa"], r["batch"], r["T"]) for r in lines] == expected
    assert all(r["ms_per_sample"] > 0 and r["ratio"] is None and r["cpu"] == cbuild.cpu_model() for r in lines)
    for r in lines:
        assert r["synops"] > 0 and abs(r["synops"] - sum(r["layer_synops"].values())) <= len(r["layer_synops"])
        assert abs(r["ns_per_synop"] - 1e6 * r["ms_per_sample"] / r["synops"]) < 1e-2
    assert lines[len(levels)]["events"] == round(2 * 128 * 128 * 20 * 0.02)
    assert f"CPU {cbuild.cpu_model()}" in proc.stderr


def test_bench_refuses_a_level_the_cpu_lacks():
    from snnstudy import cbuild

    missing = [lv for lv in cbuild.ISA_LEVELS if lv not in cbuild.cpu_isa_levels()]
    name = missing[0] if missing else "avx9"
    proc = subprocess.run([sys.executable, "-m", "snnstudy.bench", "--isa", name], capture_output=True, text=True,
                          cwd=REPO, timeout=300)
    assert proc.returncode != 0 and name in proc.stderr.strip().splitlines()[-1]


def test_bench_rejects_an_unknown_mode():
    proc = subprocess.run([sys.executable, "-m", "snnstudy.bench", "--modes", "cubic"], capture_output=True,
                          text=True, cwd=REPO, timeout=300)
    assert proc.returncode != 0 and "unknown mode 'cubic'" in proc.stderr


def test_bench_case_names_its_input_shape():
    cmd = [sys.executable, "-m", "snnstudy.bench", "--cases", "train:1:6:1x20x24", "--modes", "float",
           "--no-ref", "--repeats", "1", "--warmup", "0", "--threads", "1"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=os.environ.copy(), timeout=600)
    assert proc.returncode == 0, proc.stderr
    (line,) = [json.loads(line) for line in proc.stdout.splitlines()]
    assert (line["case"], line["in_shape"], line["T"]) == ("train", [1, 20, 24], 6)
    idle = subprocess.run([*cmd[:4], "train:1:6:1x20x24", "--modes", "event", *cmd[7:]], capture_output=True,
                          text=True, cwd=REPO, timeout=300)  # training has no event mode: nothing is timed
    assert idle.returncode == 0 and idle.stdout == "" and "none of the modes asked for applies" in idle.stderr
    bad = subprocess.run([sys.executable, "-m", "snnstudy.bench", "--cases", "train:1:6:1x20"],
                         capture_output=True, text=True, cwd=REPO, timeout=300)
    assert bad.returncode != 0 and "train:1:6:1x20" in bad.stderr


def test_bench_study_mode_counts_trained_epochs_and_threads():
    """One real (tiny) study: the epochs counted are those the trials reported, and every trial
    ran with the cores // workers torch threads the study gives its workers."""
    cmd = [sys.executable, "-m", "snnstudy.bench", "--study", "--study-workers", "1", "--study-trials", "1",
           "--study-epochs", "1"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=os.environ.copy(), timeout=900)
    assert proc.returncode == 0, proc.stderr
    (line,) = [json.loads(line) for line in proc.stdout.splitlines()]
    assert (line["case"], line["workers"], line["trials"], line["epochs"]) == ("study", 1, 1, 1)
    assert line["torch_threads_per_trial"] == [max(1, (os.cpu_count() or 1))]
    assert line["epochs_per_hour"] > 0


def test_the_cases_of_a_comparison_are_timed_in_turn():
    """Run k of every worker process before run k + 1 of any (a ratio compares runs taken side by
    side, not minutes apart), each process with its own peak RSS; a worker that fails is named."""
    import pytest

    from snnstudy.model import lockstep

    base = {"device": "cpu", "case": "infer", "batch": 1, "T": 10, "density": 0.02, "warmup": 0, "repeats": 3,
            "threads": 1, "in_shape": [2, 16, 16]}
    specs = [({**base, "impl": "ref", "mode": "float"}, None), ({**base, "impl": "ours", "mode": "event"}, None),
             ({**base, "impl": "ours", "mode": "float", "rates": True}, None)]
    def run(specs, repeats):
        return lockstep.run([(["-m", "snnstudy.model.bench", "--lockstep", json.dumps(spec)], {}, spec)
                             for spec, _ in specs], repeats)

    records = run(specs, repeats=3)
    starts = [r["run_starts"] for r in records]
    assert all(len(s) == 3 for s in starts) and [len(r["runs_ms_per_sample"]) for r in records] == [3, 3, 3]
    order = sorted((t, i, k) for i, s in enumerate(starts) for k, t in enumerate(s))
    assert [(i, k) for _, i, k in order] == [((k + j) % 3, k) for k in range(3) for j in range(3)]  # rotated rounds
    assert records[1]["synops"] > 0 and "layer_rates" in records[2] and "isa" in records[1]
    assert all(r["peak_rss_mib"] > 0 for r in records)
    with pytest.raises(RuntimeError, match="(?s)bench worker .*'density': 'dense'.* failed .*TypeError"):
        run([specs[0], ({**base, "impl": "ours", "mode": "float", "density": "dense"}, None)], repeats=1)


def test_a_ratio_is_ours_over_the_reference_of_the_same_rounds():
    import pytest

    cmd = [sys.executable, "-m", "snnstudy.bench", "--cases", "infer:1:10:2x16x16", "--modes", "float,event",
           "--repeats", "2", "--warmup", "0", "--threads", "1"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=os.environ.copy(), timeout=600)
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [r["mode"] for r in lines] == ["float", "event"]
    ref = lines[0]["ref_ms_per_sample"]
    assert ref > 0 and all(r["ref_ms_per_sample"] == ref and len(r["ref_runs_ms_per_sample"]) == 2 for r in lines)
    for r in lines:  # the reference's figure is not one of ours
        assert len(r["runs_ms_per_sample"]) == 2  # the printed figures are rounded to 0.01 ms
        assert r["ratio"] == pytest.approx(r["ms_per_sample"] / ref, rel=0.01, abs=0.01 / ref)
        assert r["ms_per_sample"] != ref and r["peak_rss_mib"] != r["ref_peak_rss_mib"]
