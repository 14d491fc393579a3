# An event encoder added from the tests: this file plus one class (tests/test_extension_points.py).
name: toy_rate
size: [8, 8]
