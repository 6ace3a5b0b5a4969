"""numba kernels: pure functions over arrays (no classes, no globals).

Every kernel is compiled with ``cache=True`` so a fresh clone pays the compilation once.
"""
