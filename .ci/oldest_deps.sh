#!/usr/bin/env bash
# The core's lower bounds are true: a fresh virtual environment with exactly the oldest versions
# that pyproject.toml allows for jax, numpy, optax and scipy (read from it, so they cannot
# drift), the project on top with --no-deps, then the optimizer tests' fast tier and the
# README's optax example. Run by .ci/run; alone: bash .ci/oldest_deps.sh
set -euo pipefail
cd "$(dirname "$0")/.."
python=${PYTHON:-python3}
venv=$(mktemp -d)
trap 'rm -rf "$venv"' EXIT
"$python" -m venv "$venv"
# shellcheck disable=SC1091
. "$venv/bin/activate"
python -m pip install -q --upgrade pip
# "name>=X" -> "name==X" for each core dependency (a bound of another form is refused).
mapfile -t pins < <(python - <<'EOF'
import re, tomllib
for req in tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]:
    m = re.fullmatch(r"([A-Za-z0-9._-]+)>=([0-9.]+)", req)
    if not m:
        raise SystemExit(f"error: dependency {req!r} has no plain lower bound (name>=X)")
    print(f"{m.group(1)}=={m.group(2)}")
EOF
)
echo "oldest core: ${pins[*]}"
# The test tools the optimizer tests import, at whatever version suits the old core.
pip install -q "${pins[@]}" pytest hypothesis
pip install -q --no-deps -e .
pip check
python -c "import jax, numpy, optax, scipy; print('installed:', 'jax', jax.__version__, \
'numpy', numpy.__version__, 'optax', optax.__version__, 'scipy', scipy.__version__)"
# No compile cache of the newer JAX's programs: each run compiles its own.
export ATMOM_TEST_JAX_CACHE=off
python -m pytest -q -p no:cacheprovider -m "not slow" tests/test_optimizers.py \
  tests/test_family.py tests/test_adaterm.py tests/test_tmomentum.py tests/test_tmomentum_fused.py
python -m pytest -q -p no:cacheprovider tests/test_packaging.py::test_readme_optax_example_runs
