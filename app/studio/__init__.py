"""The Lumistage studio: the Qt application that drives the pipeline step by step."""

import os

# OpenBLAS (numpy's BLAS) single-threaded in the studio's process, unless the user chose: its
# helper threads spin for a while after every product, and on a small machine they took a core
# from the GUI thread while the capture multiplied each photograph's basis by the LED state
# (docs/studio.md, "Issue 18, fourth session"). The heavy numerics have their own thread pools
# (numba's fitting kernels, torch). Read when numpy loads: the studio imports it after this.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
