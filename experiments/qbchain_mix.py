"""qbchain, mixed dataset: 36 expert + 34 amateur episodes, eta = 0.03 (Fig. sr1).

The experiment is data: its spec in :mod:`experiments.specs` (mixes, rows, counts, claims).
``python -m experiments.qbchain_mix --preset quick|paper|decisive`` runs it.
"""

from __future__ import annotations

from experiments.specs import SPECS

SPEC = SPECS["qbchain_mix"]
NAME, TITLE, config, claims, main = SPEC.module_api()

if __name__ == "__main__":
    raise SystemExit(main())
