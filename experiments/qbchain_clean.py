"""qbchain, clean data: 36 expert episodes only, eta = 0 (Fig. sr3).

The experiment is data: its spec in :mod:`experiments.specs` (mixes, rows, counts, claims).
``python -m experiments.qbchain_clean --preset quick|paper|decisive`` runs it.
"""

from __future__ import annotations

from experiments.specs import SPECS

SPEC = SPECS["qbchain_clean"]
NAME, TITLE, config, claims, main = SPEC.module_api()

if __name__ == "__main__":
    raise SystemExit(main())
