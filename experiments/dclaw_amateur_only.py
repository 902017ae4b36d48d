"""D'Claw valve turning from amateur data only: 7 or 14 amateur episodes (Fig. dclaw_sr2), beside 10
expert + 14 amateur.

The experiment is data: its spec in :mod:`experiments.specs` (mixes, rows, counts, claims).
``python -m experiments.dclaw_amateur_only --preset quick|paper|decisive`` runs it.
"""

from __future__ import annotations

from experiments.specs import SPECS

SPEC = SPECS["dclaw_amateur_only"]
NAME, TITLE, config, claims, main = SPEC.module_api()

if __name__ == "__main__":
    raise SystemExit(main())
