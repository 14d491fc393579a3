"""`python -m snnstudy.report NAME`: a study's or a pipeline's REPORT.md and figures, redrawn from
the MLflow (and Optuna) records into ``sweeps/NAME/``.

Everything in a report comes from the records, never from the process that trained, so a
report can be regenerated at any time and on any machine that sees the same stores. The
sections live in ``report_pipeline`` and ``report_study``, what they share in ``report_common``.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from snnstudy import tracking
from snnstudy.records import KIND_TAG, PIPELINE_TAG, STUDY_TAG, default_tracking_uri
from snnstudy.report_common import ENGINES, Records, latency_table
from snnstudy.report_pipeline import PAPER, PAPER_DEPLOYMENT, pipeline_report
from snnstudy.report_study import study_report

__all__ = ["ENGINES", "PAPER", "PAPER_DEPLOYMENT", "Records", "latency_table", "main", "pipeline_report",
           "study_report", "write_report"]


def write_report(name: str, tracking_uri: str, out_root: Path, storage: str | None = None,
                 command: str | None = None, folder: str | None = None) -> Path:
    """Write OUT_ROOT/FOLDER/REPORT.md (FOLDER defaults to the study's or pipeline's name)."""
    rec = Records(tracking_uri)
    command = command or f"python -m snnstudy.report {name}"
    kind = KIND_TAG
    pipes = rec.find(f"tags.`{kind}` = 'pipeline' and tags.`{PIPELINE_TAG}` = '{name}'")
    studies = rec.find(f"tags.`{kind}` = 'study' and tags.`{STUDY_TAG}` = '{name}'")
    if not pipes and not studies:
        known = sorted({r.data.tags.get(STUDY_TAG) or r.data.tags.get(PIPELINE_TAG) or "?"
                        for k in ("study", "pipeline") for r in rec.find(f"tags.`{kind}` = '{k}'")})
        raise SystemExit(f"no study or pipeline named {name!r} in {tracking.redact(tracking_uri)} "
                         f"(its studies and pipelines: {', '.join(known) or 'none'}; run this where the "
                         f"mlflow.db is, or pass --tracking-uri)")
    newest = max(pipes + studies, key=lambda r: r.info.start_time)
    out = out_root / (folder or name)
    if newest in pipes:
        return pipeline_report(rec, newest, out, command)
    return study_report(rec, newest, out, command, storage)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m snnstudy.report", description=__doc__.split("\n\n")[0])
    ap.add_argument("name", help="a study name (sweep.study_name) or a pipeline name (pipeline.name)")
    ap.add_argument("--tracking-uri", default=default_tracking_uri(),
                    help="MLflow store (default: ./mlflow.db)")
    ap.add_argument("--storage", default=None, help="Optuna storage (default: the URL the study recorded)")
    ap.add_argument("--out", default="sweeps", type=Path, help="reports land in OUT/NAME/ (default: sweeps)")
    ap.add_argument("--folder", default=None, help="the folder under OUT (default: NAME)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    shown = ["python -m snnstudy.report", *(argv if argv is not None else sys.argv[1:])]
    path = write_report(args.name, args.tracking_uri, args.out, args.storage, tracking.redact(" ".join(shown)),
                        args.folder)
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
