"""qbchain, learning-rate sensitivity: the paper's four rows at 3e-4, 1e-3 and 3e-3 on 36 expert +
34 amateur episodes, eta = 0.03.

The experiment is data: its spec in :mod:`experiments.specs` (mixes, rows, counts, claims).
``python -m experiments.qbchain_lr --preset quick|paper|decisive`` runs it.
"""

from __future__ import annotations

from experiments.specs import SPECS

SPEC = SPECS["qbchain_lr"]
NAME, TITLE, config, claims, main = SPEC.module_api()

if __name__ == "__main__":
    raise SystemExit(main())
