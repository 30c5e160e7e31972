"""The lab: speed measurements and device checks (not installed with the package).

Run from the repository root, e.g. ``python benchmarks/bench_inference.py --help``;
current figures are in ``docs/benchmarks.md``, the history in ``benchmarks/LOG.md``.
"""
