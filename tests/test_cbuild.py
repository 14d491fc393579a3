"""C kept as C: every kernel is a .c file that compiles with -Wall -Werror, failures are logged or
(SNNSTUDY_REQUIRE_NATIVE=1) raised, and damaged cached libraries are rebuilt."""

import logging
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from snnstudy import cbuild

PKG = Path(cbuild.__file__).resolve().parent
C_FILES = sorted(PKG.rglob("*.c"))
GOOD = "int answer(void) { return 42; }\n"
# an unused variable: only an error because of -Wall -Werror
BROKEN = "int answer(void) {\n    int unused;\n    return 42;\n}\n"


def _loaders():
    from snnstudy.data.readers import _native as evt3_native
    from snnstudy.model import native as model_native

    return [model_native, evt3_native]


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """An empty native cache, with neither SNNSTUDY_NATIVE nor SNNSTUDY_REQUIRE_NATIVE set."""
    monkeypatch.setenv("SNNSTUDY_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("SNNSTUDY_NATIVE", raising=False)
    monkeypatch.delenv("SNNSTUDY_REQUIRE_NATIVE", raising=False)
    return tmp_path / "cache" / "native"


def _source(tmp_path: Path, text: str, name: str = "kernel.c") -> Path:
    path = tmp_path / "src" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def _need_compiler():
    cc = os.environ.get("CC", "cc")
    if shutil.which(cc) is None:
        if cbuild.required():
            pytest.fail(f"SNNSTUDY_REQUIRE_NATIVE=1 but no C compiler {cc!r}")
        pytest.skip(f"no C compiler {cc!r}")


def test_no_python_file_holds_c_source():
    c_line = re.compile(r'^\s*#(include\s*[<"]|define\s|pragma\s)', re.M)  # Python comments: "# ..."
    offenders = [str(p.relative_to(PKG)) for p in PKG.rglob("*.py") if c_line.search(p.read_text())]
    assert not offenders, f"C source inside Python files: {offenders}"


def test_every_c_file_is_built_by_a_loader():
    built = {Path(s).resolve() for mod in _loaders() for s in mod.SOURCES}
    assert C_FILES and set(C_FILES) == built


@pytest.mark.parametrize("level", list(cbuild.ISA_LEVELS))
@pytest.mark.parametrize("path", C_FILES, ids=lambda p: str(p.relative_to(PKG)))
def test_c_file_compiles_with_wall_werror(path, level):
    """At every vector level, whether or not this CPU runs it (compiling needs no CPU support)."""
    _need_compiler()
    cmd = [os.environ.get("CC", "cc"), "-Wall", "-Werror", "-fopenmp", "-fsyntax-only", *cbuild.isa_flags(level),
           str(path)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


@pytest.mark.parametrize("index", [0, 1], ids=["model", "evt3"])
def test_shipped_libraries_build_and_load_under_require(monkeypatch, index):
    """Through cbuild with each loader's own flags (the shared cache: usually already built)."""
    _need_compiler()
    mod = _loaders()[index]
    monkeypatch.delenv("SNNSTUDY_NATIVE", raising=False)
    monkeypatch.setenv("SNNSTUDY_REQUIRE_NATIVE", "1")
    monkeypatch.setattr(mod, "_TRIED", False)
    monkeypatch.setattr(mod, "_LIB", None)
    assert mod.lib() is not None


def test_broken_source_raises_with_the_compiler_message_under_require(cache, tmp_path, monkeypatch):
    _need_compiler()
    src = _source(tmp_path, BROKEN)
    monkeypatch.setenv("SNNSTUDY_REQUIRE_NATIVE", "1")
    with pytest.raises(cbuild.NativeBuildError) as err:
        cbuild.load("t_broken", [src])
    msg = str(err.value)
    assert f"{src}:2:" in msg and "unused" in msg and "SNNSTUDY_REQUIRE_NATIVE=1" in msg
    assert not list(cache.glob("*"))  # no library, no temp file left


def test_broken_source_falls_back_with_a_logged_warning(cache, tmp_path, caplog):
    _need_compiler()
    src = _source(tmp_path, BROKEN)
    with caplog.at_level(logging.WARNING, logger="snnstudy.cbuild"):
        assert cbuild.load("t_broken", [src], fallback="the test's fallback") is None
    (rec,) = [r for r in caplog.records if r.name == "snnstudy.cbuild"]
    text = rec.getMessage()
    assert rec.levelno == logging.WARNING
    assert "falling back to the test's fallback" in text and f"{src}:2:" in text and "-Werror" in text


def test_native_0_is_a_quiet_fallback_even_under_require(cache, tmp_path, monkeypatch, caplog):
    src = _source(tmp_path, BROKEN)
    monkeypatch.setenv("SNNSTUDY_NATIVE", "0")
    monkeypatch.setenv("SNNSTUDY_REQUIRE_NATIVE", "1")
    with caplog.at_level(logging.DEBUG, logger="snnstudy.cbuild"):
        assert cbuild.load("t_broken", [src]) is None
    assert not caplog.records and not cache.exists()


def test_missing_compiler_is_reported(cache, tmp_path, monkeypatch, caplog):
    src = _source(tmp_path, GOOD)
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    with caplog.at_level(logging.WARNING, logger="snnstudy.cbuild"):
        assert cbuild.load("t_good", [src]) is None
    assert "no C compiler" in caplog.text and "falling back" in caplog.text
    monkeypatch.setenv("SNNSTUDY_REQUIRE_NATIVE", "1")
    with pytest.raises(cbuild.NativeBuildError, match="no C compiler"):
        cbuild.load("t_good", [src])


_LOAD_SCRIPT = "import sys; from snnstudy import cbuild; print(cbuild.load('t_good', [sys.argv[1]]).answer())"


def _load_in_subprocess(src: Path, **env):
    """In a fresh process: loading a damaged library (if the check missed it) may kill it by SIGBUS."""
    return subprocess.run([sys.executable, "-c", _LOAD_SCRIPT, str(src)], capture_output=True, text=True,
                          timeout=300, env={**os.environ, **env}, cwd=Path(cbuild.__file__).parents[1])


@pytest.mark.parametrize("damage", ["truncated", "empty", "overwritten"])
def test_damaged_cached_library_is_rebuilt(cache, tmp_path, damage):
    _need_compiler()
    src = _source(tmp_path, GOOD)
    first = _load_in_subprocess(src)
    assert first.returncode == 0 and first.stdout.strip() == "42", first.stderr
    (lib,) = cache.glob("t_good_*.so")
    assert lib == cbuild.library_path("t_good", [src], ("-O2",))
    data = bytearray(lib.read_bytes())
    if damage == "truncated":
        data = data[: len(data) // 2]
    elif damage == "empty":
        data = bytearray()
    else:
        at = len(data) // 3
        data[at: at + 64] = bytes(b ^ 0xFF for b in data[at: at + 64])
    lib.write_bytes(bytes(data))
    again = _load_in_subprocess(src, SNNSTUDY_REQUIRE_NATIVE="1")
    assert again.returncode == 0 and again.stdout.strip() == "42", again.stderr
    assert "is damaged" in again.stderr and "rebuilding it" in again.stderr
    assert cbuild._intact(lib) and [p.name for p in cache.iterdir()] == [lib.name]


def test_library_that_fails_to_load_is_rebuilt_once_then_reported(cache, tmp_path, monkeypatch, caplog):
    """It links (a shared library may leave symbols undefined) but dlopen resolves them: it fails."""
    _need_compiler()
    src = _source(tmp_path, "int missing_symbol(void);\nint answer(void) { return missing_symbol(); }\n")
    with caplog.at_level(logging.WARNING, logger="snnstudy.cbuild"):
        assert cbuild.load("t_unloadable", [src]) is None
    assert "was built but fails to load" in caplog.text and "missing_symbol" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="snnstudy.cbuild"):
        assert cbuild.load("t_unloadable", [src]) is None
    texts = [r.getMessage() for r in caplog.records]
    assert len(texts) == 2 and "rebuilding it" in texts[0] and "was rebuilt but fails to load" in texts[1]
    monkeypatch.setenv("SNNSTUDY_REQUIRE_NATIVE", "1")
    with pytest.raises(cbuild.NativeBuildError, match="missing_symbol"):
        cbuild.load("t_unloadable", [src])


def test_concurrent_first_builds_share_one_complete_library(cache, tmp_path):
    _need_compiler()
    src = _source(tmp_path, GOOD)
    procs = [subprocess.Popen([sys.executable, "-c", _LOAD_SCRIPT, str(src)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, cwd=Path(cbuild.__file__).parents[1],
                              env={**os.environ, "SNNSTUDY_REQUIRE_NATIVE": "1"}) for _ in range(4)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [e for _, e in outs]
    assert [o.strip() for o, _ in outs] == ["42"] * 4
    (lib,) = cache.iterdir()  # no temp file left behind
    assert cbuild._intact(lib)


def test_cache_key_follows_sources_headers_and_flags(tmp_path):
    src = _source(tmp_path, '#include "k.h"\n' + GOOD)
    header = _source(tmp_path, "#define K 1\n", "k.h")
    key = cbuild.cache_key([src], ("-O2",))
    assert cbuild.cache_key([src], ("-O2",)) == key
    assert cbuild.cache_key([src], ("-O3",)) != key
    header.write_text("#define K 2\n")
    key_h = cbuild.cache_key([src], ("-O2",))
    assert key_h != key
    src.write_text(src.read_text() + "\n")
    assert cbuild.cache_key([src], ("-O2",)) not in (key, key_h)


def test_an_installed_package_finds_its_c_sources(tmp_path):
    """A wheel (not an editable install) ships the .c/.h files and its loaders build from them."""
    _need_compiler()
    pytest.importorskip("setuptools")
    repo = PKG.parent
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(repo / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    shutil.copytree(repo / "snnstudy", src / "snnstudy", ignore=ignore)
    shutil.copytree(repo / "conf", src / "conf", ignore=ignore)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run([*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", str(tmp_path / "wheel"), str(src)],
                   check=True, capture_output=True, timeout=300)
    (wheel,) = (tmp_path / "wheel").glob("*.whl")
    target = tmp_path / "site"
    subprocess.run([*pip, "install", "--no-deps", "--target", str(target), str(wheel)],
                   check=True, capture_output=True, timeout=300)
    script = ("import snnstudy; from snnstudy.model import native; from snnstudy.data.readers import _native\n"
              "paths = [*native.SOURCES, *_native.SOURCES]\n"
              "assert all(p.is_file() and p.is_relative_to(sys.argv[1]) for p in paths), paths\n"
              "assert native.lib() is not None and _native.lib() is not None\n"
              "from snnstudy.data import sources\n"  # the vocabulary tables ship too
              "assert sources.VOCAB_DIR.is_relative_to(sys.argv[1]) and sources.vocabulary('core')\n"
              "print(snnstudy.__file__)")
    env = {**os.environ, "PYTHONPATH": str(target), "SNNSTUDY_REQUIRE_NATIVE": "1"}
    env.pop("SNNSTUDY_NATIVE", None)
    proc = subprocess.run([sys.executable, "-c", "import sys\n" + script, str(target)], capture_output=True,
                          text=True, timeout=600, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert Path(proc.stdout.strip()).is_relative_to(target)
