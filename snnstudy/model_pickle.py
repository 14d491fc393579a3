"""The pickle module of the MLflow models a run logs (``mlflow.pytorch.log_model(pickle_module=...)``).

A network is pickled by reference to snnstudy's own classes (so ``mlflow.pytorch.load_model``
rebuilds it in any process where snnstudy imports), and it loads back only what a network is
made of: snnstudy's and torch's module classes, their parameter dataclasses, and tensors. A
model file that names any other global (``os.system``, a class of some other package) is
refused before that global is imported, so loading a run's model cannot run foreign code.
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


class Unpickler(pickle.Unpickler):
    """Resolves only the globals a pickled snnstudy network needs."""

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
