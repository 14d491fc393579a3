# An event encoder added from outside the package: this file plus one class (tests/toy_plugins.py).
name: toy_rate
module: toy_plugins
size: [32, 32]
