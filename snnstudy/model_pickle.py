"""The pickle module of the MLflow models a run logs (``mlflow.pytorch.log_model(pickle_module=...)``).

A network is pickled by reference to snnstudy's own classes (so ``mlflow.pytorch.load_model``
rebuilds it in any process where snnstudy imports), and it loads back only what a network is
made of: snnstudy's and torch's module classes, their parameter dataclasses, and tensors. A
model file that names any other global (``os.system``, a class of some other package) is
refused before that global is imported, so loading a run's model cannot run foreign code.

``mlflow.pytorch.log_model(pickle_module=...)`` writes this module's name into the model's
MLmodel file, and ``mlflow.pytorch.load_model`` loads the model with it: it is what reads a
run's MLflow model in any process.
"""

from __future__ import annotations

import dataclasses
import importlib
import pickle
from pickle import Pickler, dump

__all__ = ["Pickler", "Unpickler", "dump", "load", "loads"]

_EXACT = {
    ("collections", "OrderedDict"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("torch._utils", "_rebuild_tensor_v2"),
    ("torch._utils", "_rebuild_parameter"),
    ("torch._utils", "_rebuild_parameter_with_state"),
    ("torch", "Size"),
    ("torch", "device"),
}
_CLASS_MODULES = ("snnstudy.model.", "torch.nn.modules.")


def _part(obj) -> bool:
    """A module class or parameter dataclass (what ``find_class`` admits besides ``_EXACT``)."""
    import torch

    return isinstance(obj, type) and (issubclass(obj, torch.nn.Module) or dataclasses.is_dataclass(obj))


def _refuse_call(cls: type):
    raise pickle.UnpicklingError(
        f"this model file calls {cls.__module__}.{cls.__qualname__} with arguments it chose, which a pickled "
        "network never does (its modules are restored, not constructed); refusing to load it")


class Unpickler(pickle._Unpickler):
    """Resolves only the globals a pickled snnstudy network needs, and restores its modules and
    dataclasses the way pickle saves them (``cls.__new__(cls)``, then their state), never by
    calling them: a call runs ``__init__`` with arguments from the file, and ``nn.Linear(N, N)``
    allocates N*N floats from a few bytes. That needs the pure-Python unpickler (the C one has no
    hook per opcode); a network's pickle is a few KB, its tensors are separate records."""

    dispatch = dict(pickle._Unpickler.dispatch)

    def load_reduce(self):
        if _part(self.stack[-2]):
            _refuse_call(self.stack[-2])
        super().load_reduce()

    def load_newobj(self):
        if _part(self.stack[-2]) and self.stack[-1]:
            _refuse_call(self.stack[-2])
        super().load_newobj()

    def load_newobj_ex(self):
        if _part(self.stack[-3]) and (self.stack[-2] or self.stack[-1]):
            _refuse_call(self.stack[-3])
        super().load_newobj_ex()

    def _instantiate(self, klass, args):  # the INST and OBJ opcodes
        if _part(klass) and (args or hasattr(klass, "__getinitargs__")):
            _refuse_call(klass)
        super()._instantiate(klass, args)

    dispatch[pickle.REDUCE[0]] = load_reduce
    dispatch[pickle.NEWOBJ[0]] = load_newobj
    dispatch[pickle.NEWOBJ_EX[0]] = load_newobj_ex

    def find_class(self, module: str, name: str):
        if module == "__builtin__":  # protocol 2 spells builtins this way
            module = "builtins"
        if (module, name) in _EXACT:
            return super().find_class(module, name)
        if module == "torch":
            import torch

            obj = getattr(torch, name, None)
            if isinstance(obj, torch.dtype):
                return obj
        elif module.startswith(_CLASS_MODULES) and "." not in name:
            import torch

            obj = getattr(importlib.import_module(module), name, None)
            if isinstance(obj, type) and (issubclass(obj, torch.nn.Module) or (
                    module.startswith("snnstudy.") and dataclasses.is_dataclass(obj))):
                return obj
        raise pickle.UnpicklingError(
            f"this model file refers to {module}.{name}, which is not part of an snnstudy network; "
            "refusing to load it")


def load(file, **kwargs):
    return Unpickler(file, **kwargs).load()


def loads(data: bytes, **kwargs):
    import io

    return load(io.BytesIO(data), **kwargs)
