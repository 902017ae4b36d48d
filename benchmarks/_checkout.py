"""Puts the repository root on ``sys.path``, for the scripts here that import envs/ or
experiments/: those are not installed (they run from a checkout), and ``python benchmarks/x.py``
puts only this folder on the path. ``import _checkout`` before importing them."""

import os
import sys

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:
    sys.path.insert(1, _ROOT)
