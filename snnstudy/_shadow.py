"""One clear line when a folder named ``snnstudy`` (in the working directory or on PYTHONPATH)
hides the installed package: Python then imports that folder as an empty namespace package, and
every command would fail with "cannot import name ... (unknown location)"."""

import sys


def check() -> None:
    pkg = sys.modules.get("snnstudy")
    if pkg is not None and getattr(pkg, "__file__", None) is None:
        where = next(iter(getattr(pkg, "__path__", [])), "a folder named snnstudy")
        raise SystemExit(f"error: {where} hides the installed snnstudy package (Python imports that folder "
                         "instead); run from another folder, or rename it")


check()
