"""The tiny demo datasets of the end-to-end experiment tests (a helper, not a test module).

Three expert episodes (one for validation) and two amateur ones per task: test_experiments,
test_experiments_study and test_dose train on these, and the session fixtures in conftest.py
generate each once per test process (``tiny_datasets``). Eight episodes per compiled rollout, as
tests/test_demos.py and the notebooks roll them out: the persistent compilation cache then
serves one compiled rollout per task to all of them.
"""

from __future__ import annotations

from envs.demos import GeneratorConfig

TINY = {
    "qbchain": GeneratorConfig("qbchain", n_expert=3, n_valid=1, n_amateur=2, seed=0,
                               batch_size=8, keep_failed=True),
    "dclaw": GeneratorConfig("dclaw", n_expert=3, n_valid=1, n_amateur=2, seed=0,
                             batch_size=8, keep_failed=True),
}
