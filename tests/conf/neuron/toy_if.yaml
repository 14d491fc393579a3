# A neuron model added from the tests: this file plus one class (tests/test_extension_points.py).
name: toy_if
threshold: 1.0
decay: 0.8                   # fraction of the voltage kept per step
dropout: 0.0
norm: none
mode: float
