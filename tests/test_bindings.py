"""The C boundary is declared in csrc/kernels.h; the ctypes bindings in snnstudy/model/native.py
must agree with it: every bound function's argument kinds and return type, and the two
structures' fields. Parsed from the header text (no compiler needed), and shown to catch a
mismatch by mutating the header."""

import ctypes
import re
from pathlib import Path

import pytest

from snnstudy.model import native

HEADER = Path(native.__file__).with_name("csrc") / "kernels.h"
#: exported for C callers only (the event engine asks it of itself); no Python binding
C_ONLY = {"snn_event_layer0_ahead"}
_KINDS = {"int64_t": ctypes.c_int64, "double": ctypes.c_double, "int": ctypes.c_int, "void": None}


def _clean(text: str) -> str:
    text = re.sub(r"/\*.*?\*/", " ", text, flags=re.S)
    return text.replace("\\\n", " ")


def _expand(text: str) -> str:
    """The header with SNN_DECLARE_DENSE(T_, SUF) expanded as the preprocessor would."""
    m = re.search(r"#define\s+SNN_DECLARE_DENSE\(T_,\s*SUF\)(.*?)\n", text)
    body = m.group(1)
    out = text[: m.start()] + "\n" + text[m.end():]
    for ctype, suf in re.findall(r"^SNN_DECLARE_DENSE\((\w+),\s*(\w+)\)", text, flags=re.M):
        out += "\n" + re.sub(r"\bT_\b", ctype, body).replace("##SUF", suf)
    return re.sub(r"^SNN_DECLARE_DENSE\(.*$", "", out, flags=re.M)


def _kind(decl: str):
    decl = decl.strip()
    if "*" in decl:
        return ctypes.c_void_p
    words = decl.replace("const ", "").split()
    return _KINDS[words[0]]


def header_functions(text: str) -> dict[str, tuple[object, list]]:
    """name -> (return kind, [argument kinds]) of every prototype in the header."""
    src = _expand(_clean(text))
    src = re.sub(r"^\s*#.*$", "", src, flags=re.M)
    funcs = {}
    for chunk in re.split(r"[;{}]", src):  # a prototype is one chunk: "ret name(args)"
        m = re.fullmatch(r"\s*([\w\s\*]+?)\s*\b(\w+)\s*\(([^()]*)\)\s*", chunk)
        if m is None:
            continue
        ret, name, args = m.groups()
        if ret.strip() in ("typedef", "") or name.startswith("SNN_"):
            continue
        params = [] if args.strip() in ("", "void") else [_kind(a) for a in args.split(",")]
        funcs[name] = (_kind(ret), params)
    return funcs


def header_struct(text: str, name: str) -> list[str]:
    """The member names of ``typedef struct {...} name;``, in order."""
    body = re.search(r"typedef struct \{([^{}]*)\}\s*" + name + r"\s*;", _clean(text)).group(1)
    return [re.findall(r"\w+", seg)[-1] for decl in body.split(";") if decl.strip() for seg in decl.split(",")]


class _Recorder:
    """Stands in for the loaded library: remembers the argtypes/restype _declare sets."""

    def __init__(self) -> None:
        self.functions: dict[str, object] = {}

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return self.functions.setdefault(name, type("Fn", (), {})())


def bound_functions() -> dict[str, tuple[object, list]]:
    rec = _Recorder()
    native._declare(rec)
    return {name: (getattr(fn, "restype", None), list(fn.argtypes)) for name, fn in rec.functions.items()}


def disagreements(header_text: str) -> list[str]:
    have, bound = header_functions(header_text), bound_functions()
    problems = [f"{n}: bound in native.py but not declared in kernels.h" for n in sorted(set(bound) - set(have))]
    problems += [f"{n}: declared in kernels.h but not bound" for n in sorted(set(have) - set(bound) - C_ONLY)]
    for name in sorted(set(have) & set(bound)):
        (ret_h, args_h), (ret_b, args_b) = have[name], bound[name]
        if args_h != args_b:
            problems.append(f"{name}: kernels.h takes {[getattr(a, '__name__', a) for a in args_h]}, native.py "
                            f"binds {[getattr(a, '__name__', a) for a in args_b]}")
        if ret_b is not None and ret_h is not ret_b:
            problems.append(f"{name}: kernels.h returns {ret_h}, native.py says {ret_b}")
        if ret_b is None and ret_h not in (None, ctypes.c_int):  # ctypes' default restype is int
            problems.append(f"{name}: returns {ret_h.__name__} in kernels.h, but native.py sets no restype")
    for struct, mirror in (("layer_t", native.Layer), ("ev_list_t", native.EventList)):
        fields = header_struct(header_text, struct)
        if fields != [f for f, _ in mirror._fields_]:
            problems.append(f"{struct}: kernels.h has {fields}, native.{mirror.__name__} {[f for f, _ in mirror._fields_]}")
    return problems


def test_kernels_h_and_the_ctypes_bindings_agree():
    text = HEADER.read_text()
    assert len(header_functions(text)) >= 30  # the parser found the header's prototypes
    assert disagreements(text) == []


@pytest.mark.parametrize("mutation", ["drop an argument", "change a type", "rename a function", "add a field"])
def test_a_mutated_header_is_caught(mutation):
    text = HEADER.read_text()
    if mutation == "drop an argument":
        bad = text.replace("const uint8_t* x, int64_t batch, int64_t steps,", "const uint8_t* x, int64_t steps,", 1)
    elif mutation == "change a type":
        bad = text.replace("int64_t n_layers, const ev_list_t* list, int64_t steps",
                           "int64_t n_layers, const ev_list_t* list, double steps", 1)
    elif mutation == "rename a function":
        bad = text.replace("void scan_##SUF(", "void scan2_##SUF(", 1)
    else:
        bad = text.replace("int64_t t0_us, dt_us, sensor_w, sensor_h, binary;",
                           "int64_t t0_us, dt_us, sensor_w, sensor_h, binary, extra;", 1)
    assert bad != text
    assert disagreements(bad), mutation
