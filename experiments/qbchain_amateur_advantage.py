"""qbchain, amateur advantage: 15 expert episodes plus 0..34 amateur ones (Fig. sr2).

The experiment is data: its spec in :mod:`experiments.specs` (mixes, rows, counts, claims).
``python -m experiments.qbchain_amateur_advantage --preset quick|paper|decisive`` runs it.
"""

from __future__ import annotations

import sys

from experiments.specs import SPECS

SPEC = SPECS["qbchain_amateur_advantage"]
NAME, TITLE = SPEC.name, SPEC.title
config = SPEC.config
claims = SPEC.claims_for
main = SPEC.main

if __name__ == "__main__":
    sys.exit(main())
