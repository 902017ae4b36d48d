"""qbchain, dose-response (exploratory): amateur share of pairs x amateur skill, no claims.

The experiment is data: its spec in :mod:`experiments.specs` (mixes, rows, counts, claims).
``python -m experiments.qbchain_dose --preset quick|paper|decisive`` runs it.
"""

from __future__ import annotations

from experiments.specs import SPECS

SPEC = SPECS["qbchain_dose"]
NAME, TITLE, config, claims, main = SPEC.module_api()

if __name__ == "__main__":
    raise SystemExit(main())
