"""qbchain, amateur advantage: 15 expert episodes plus 0..34 amateur ones (Fig. sr2).

The experiment is data: its spec in :mod:`experiments.specs` (mixes, rows, counts, claims).
``python -m experiments.qbchain_amateur_advantage --preset quick|paper|decisive`` runs it.
"""

from __future__ import annotations

from experiments.specs import SPECS

SPEC = SPECS["qbchain_amateur_advantage"]
NAME, TITLE, config, claims, main = SPEC.module_api()

if __name__ == "__main__":
    raise SystemExit(main())
