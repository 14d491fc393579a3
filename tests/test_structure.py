"""The house's shape, drawn from the code's own imports: no circles, data flowing one way."""

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "snnstudy"
#: What snnstudy.data may import from the rest of the package: the shared leaves only.
DATA_MAY_USE = {"snnstudy", "snnstudy.errors", "snnstudy.registry", "snnstudy.cbuild", "snnstudy.progress",
                "snnstudy.records", "snnstudy.redact", "snnstudy.hdf5", "snnstudy._shadow"}


def _graph() -> dict[str, set[str]]:
    mods = {}
    for f in PKG.rglob("*.py"):
        name = ".".join(f.relative_to(PKG.parent).with_suffix("").parts)
        mods[name.removesuffix(".__init__")] = f
    edges = {m: set() for m in mods}
    for m, f in mods.items():
        pkg = m if f.name == "__init__.py" else m.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(f.read_text())):  # module-level and deferred imports alike
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1] if node.level else []
                mod = ".".join(base + ([node.module] if node.module else []))
                targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
            else:
                continue
            for t in targets:
                while t and t not in mods:
                    t = t.rsplit(".", 1)[0] if "." in t else ""
                parent_or_child = t.startswith(m + ".") or m.startswith(t + ".")
                if t and t != m and not parent_or_child:
                    edges[m].add(t)
    return edges


def _cycles(g):
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in g[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in g:
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    assert _cycles(_graph()) == []


def test_data_imports_nothing_above_it():
    g = _graph()
    up = {m: sorted(t for t in ts if not t.startswith("snnstudy.data") and t not in DATA_MAY_USE)
          for m, ts in g.items() if m.startswith("snnstudy.data")}
    assert {m: t for m, t in up.items() if t} == {}


def test_reports_are_drawn_from_the_records_alone():
    assert not {"snnstudy.study", "snnstudy.pipeline", "snnstudy.job"} & _graph()["snnstudy.report"]


def test_report_imports_no_torch():
    """Writing a report reads records only: no torch, model or data (a subprocess: a clean import)."""
    import subprocess
    import sys

    code = "import sys, snnstudy.report; print(sorted(m for m in ('torch', 'snnstudy.arms', 'snnstudy.model.network') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stdout + out.stderr


def test_every_artifact_name_in_records_is_used():
    """Record names live in snnstudy.records and are written through it (not as literals)."""
    import re

    from snnstudy import records

    names = [n for n in dir(records) if re.fullmatch(r"[A-Z_]+_(ARTIFACT|PNG|CSV)", n)]
    code = "\n".join(f.read_text() for f in PKG.rglob("*.py") if f.name != "records.py")
    unused = [n for n in names if not re.search(rf"\b{n}\b", code)]
    assert names and unused == []
