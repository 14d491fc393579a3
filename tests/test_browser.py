"""The links a run prints, opened in a real browser (headless Chromium) against `mlflow ui`: they
land on the Model-training view with the accuracy metrics, not on MLflow 3's GenAI onboarding."""

import html
import os
import re
import shutil
import subprocess
import sys

import pytest
from conftest import TINY_DATA, free_port, wait_for_health

BROWSER = os.environ.get("SNNSTUDY_TEST_BROWSER") or shutil.which("chromium")
pytestmark = pytest.mark.skipif(not BROWSER, reason="needs Chromium (.ci/browser.sh installs Debian's; or set "
                                                    "SNNSTUDY_TEST_BROWSER=/path/to/chromium)")


def _page_text(url: str, screenshot=None) -> str:
    """The page's text once its scripts have run (Chromium's virtual time lets the app render)."""
    args = [BROWSER, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=20000",
            "--window-size=1500,900"]
    if screenshot:
        subprocess.run([*args, f"--screenshot={screenshot}", url], capture_output=True, timeout=180)
    dom = subprocess.run([*args, "--dump-dom", url], capture_output=True, text=True, timeout=180).stdout
    text = re.sub(r"<script.*?</script>|<style.*?</style>", " ", dom, flags=re.S)
    return re.sub(r"\s+", " ", html.unescape(re.sub(r"<[^>]+>", " ", text)))


def test_the_printed_links_open_the_model_training_view_with_the_metrics(tmp_path):
    res = subprocess.run([sys.executable, "-m", "snnstudy", *TINY_DATA, f"cache_dir={tmp_path}/cache"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    links = re.findall(r"(http://127\.0\.0\.1:5000/\S+)", res.stdout)
    run_link = next(u for u in links if "/runs/" in u)
    exp_link = next(u for u in links if "viewStateShareKey" in u)
    port = free_port()
    ui = subprocess.Popen([sys.executable, "-m", "mlflow", "ui", "--backend-store-uri", f"sqlite:///{tmp_path}/mlflow.db",
                           "--port", str(port), "--workers", "1"], cwd=tmp_path, stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
    try:
        wait_for_health(f"http://127.0.0.1:{port}")
        run_page = _page_text(run_link.replace(":5000", f":{port}"))
        exp_page = _page_text(exp_link.replace(":5000", f":{port}"), screenshot=tmp_path / "runs.png")
        from mlflow.tracking import MlflowClient

        (model,) = MlflowClient(f"sqlite:///{tmp_path}/mlflow.db").search_logged_models(["1"])
        assert {"val/accuracy", "test/accuracy", "latency/event_sample_ms"} <= {m.key for m in model.metrics}
        model_page = _page_text(f"http://127.0.0.1:{port}/#/experiments/1/models/{model.model_id}?"
                                "workflowType=machine_learning")
    finally:
        ui.terminate()
        ui.wait(30)
    for page in (run_page, exp_page):
        assert "Send your first trace" not in page and "Model registry" in page, page[:1500]  # the ML side bar
        assert "val/accuracy" in page and "test/accuracy" in page, page[:3000]
    assert "Model metrics" in run_page and "latency/event_sample_ms" in run_page
    assert "shared view" in exp_page and "latency/event_sample_ms" in exp_page, exp_page[:3000]  # a column
    assert (tmp_path / "runs.png").stat().st_size > 10_000
    assert "val/accuracy" in model_page and "test/accuracy" in model_page, model_page[:3000]  # the model's page
