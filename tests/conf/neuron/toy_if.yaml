# A neuron model added from outside the package: this file plus one class (tests/toy_plugins.py).
name: toy_if
module: toy_plugins          # imported first (on the path: tests/ under pytest, PYTHONPATH otherwise)
threshold: 1.0
decay: 0.8                   # fraction of the voltage kept per step
dropout: 0.0
norm: none
mode: float
