"""Timings and memory figures (``lumistage bench ...``), one module per thing measured.

Measurement code only: product modules never import this package (an import-linter
contract). Nothing here runs in the tests but the code paths the benchmarks share with
them. See docs/ for the figures each prints.
"""
