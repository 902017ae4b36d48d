"""qbchain, learning-rate sensitivity: the paper's four rows at 3e-4, 1e-3 and 3e-3 on 36 expert +
34 amateur episodes, eta = 0.03.

The experiment is data: its spec in :mod:`experiments.specs` (mixes, rows, counts, claims).
``python -m experiments.qbchain_lr --preset quick|paper|decisive`` runs it.
"""

from __future__ import annotations

import sys

from experiments.specs import SPECS

SPEC = SPECS["qbchain_lr"]
NAME, TITLE = SPEC.name, SPEC.title
config = SPEC.config
claims = SPEC.claims_for
main = SPEC.main

if __name__ == "__main__":
    sys.exit(main())
