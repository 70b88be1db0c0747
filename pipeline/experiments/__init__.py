"""The paper's figures and parameter sweeps (``lumistage experiment ...``), one module each.

Slow by design and never part of the tests; product modules never import this package
(an import-linter contract).
"""
