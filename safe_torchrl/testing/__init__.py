"""What the tests and the benchmarks share: reference QP problems and solver, the invariance grid.

Not part of the library's API; kept in the package (as TorchRL keeps ``torchrl.testing``) so that
tests and benchmarks import one definition and never each other.
"""
