"""Packaging: the core install is the optimizers alone, each extra names itself when missing, and
every import of the project is declared in pyproject.toml."""

from __future__ import annotations

import ast
import configparser
import functools
import importlib
import importlib.metadata
import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
PROJECT = PYPROJECT["project"]
OWN = {"atmom", "atmom_cpu", "envs", "experiments"}

# A Python run in which the named top-level packages cannot be imported, as if not installed.
_BLOCK = """
import sys
BLOCKED = {blocked!r}
already = sorted(m for m in sys.modules if m.partition(".")[0] in BLOCKED)
assert not already, f"imported before the block: {{already}}"

class _NotInstalled:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
        return None

sys.meta_path.insert(0, _NotInstalled())
"""

HEAVY = ("flax", "orbax", "h5py", "tqdm", "mujoco", "brax", "matplotlib", "PIL", "imageio",
         "imageio_ffmpeg", "warp")
BC = ("flax", "orbax", "h5py", "tqdm")


def run_without(blocked, code: str, *args: str) -> subprocess.CompletedProcess:
    script = _BLOCK.format(blocked=set(blocked)) + textwrap.dedent(code)
    return subprocess.run([sys.executable, "-c", script, *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=300, env=_env())


def _env():
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")
    return env


def last_line(stderr: str) -> str:
    return stderr.strip().splitlines()[-1]


@pytest.mark.slow
def test_optimizers_need_only_the_core_dependencies():
    proc = run_without(HEAVY, """
        import json
        import jax
        import jax.numpy as jnp
        import optax

        import atmom

        missing = [n for n in atmom.__all__ if not hasattr(atmom, n)]
        params = {"w": jnp.zeros(3), "b": jnp.zeros(())}
        grads = {"w": jnp.array([1.0, -2.0, 3.0]), "b": jnp.array(0.5)}
        tx = optax.chain(optax.clip_by_global_norm(10.0), atmom.at_adam(1e-2))
        state = tx.init(params)

        @jax.jit
        def step(p, s):
            u, s = tx.update(grads, s, p)
            return optax.apply_updates(p, u), s

        for _ in range(3):
            params, state = step(params, state)
        k = atmom.dof_factors(state, like=params)
        made = {name: type(atmom.optimizer_by_name(name)(1e-3).init(params)).__name__
                for name in atmom.OPTIMIZER_REGISTRY}
        print(json.dumps({"missing": missing, "w": [float(x) for x in params["w"]],
                          "k": float(k["w"]), "made": sorted(made),
                          "heavy": sorted(m for m in sys.modules
                                          if m.partition(".")[0] in BLOCKED)}))
    """)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["missing"] == []
    # Three steps against a constant gradient move every weight against its sign.
    assert all(w != 0 and (w < 0) == (g > 0) for w, g in zip(out["w"], (1.0, -2.0, 3.0),
                                                              strict=True))
    assert out["k"] > 0
    assert {"adam", "t_adam", "at_adam"} <= set(out["made"])
    assert out["heavy"] == []


@pytest.mark.slow
@pytest.mark.parametrize("module", ["atmom.bc.policy", "atmom.bc.data", "atmom.bc.checkpoint",
                                    "atmom.bc.train", "atmom.bc.bcnd", "atmom.bc.step"])
def test_bc_stack_without_its_extra_names_the_extra(module):
    proc = run_without(BC, f"import {module}")
    assert proc.returncode == 1
    line = last_line(proc.stderr)
    assert line.startswith("atmom._extras.MissingExtraError: atmom.")
    assert line.endswith('which is not installed: pip install "atmom[bc]"'), line
    # One line: the message, with no chained "During handling ..." traceback above it.
    assert "During handling" not in proc.stderr
    assert proc.stderr.count("Traceback") == 1


@pytest.mark.slow
def test_bc_submodules_load_on_first_use_and_name_a_missing_extra():
    proc = run_without(BC, """
        import sys
        import atmom.bc
        assert not [m for m in sys.modules if m.startswith("atmom.bc.")], "imported at once"
        assert {"policy", "data", "train", "stats"} <= set(dir(atmom.bc))
        atmom.bc.policy
    """)
    assert proc.returncode == 1
    assert last_line(proc.stderr) == ("atmom._extras.MissingExtraError: atmom.bc.policy needs "
                                      'flax, which is not installed: pip install "atmom[bc]"')
    assert "During handling" not in proc.stderr and proc.stderr.count("Traceback") == 1


def test_bc_submodules_are_attributes_of_the_package():
    import atmom.bc

    assert atmom.bc.stats is importlib.import_module("atmom.bc.stats")
    assert atmom.bc.policy.Policy is importlib.import_module("atmom.bc.policy").Policy
    assert {"checkpoint", "data", "evaluate", "export", "fit", "policy", "stats", "train"} <= set(
        dir(atmom.bc))
    assert not any(name.startswith("_") for name in atmom.bc._SUBMODULES)
    with pytest.raises(AttributeError, match="module 'atmom.bc' has no attribute 'nope'"):
        atmom.bc.nope  # noqa: B018


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_each_missing_bc_package_is_named():
    proc = run_without(("h5py",), """
        try:
            import atmom.bc.data
        except ImportError as err:
            print(err)
        import atmom.bc.policy  # flax is there: only the data module needs h5py
    """)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == ('atmom.bc.data needs h5py, which is not installed: '
                                   'pip install "atmom[bc]"')


@pytest.mark.slow
@pytest.mark.parametrize("blocked", [("brax",), ("mujoco",), ("mujoco", "brax")])
def test_envs_without_their_extra_names_the_extra(blocked):
    proc = run_without(blocked, "import envs.qbchain")
    assert proc.returncode == 1
    line = last_line(proc.stderr)
    assert line.startswith("atmom._extras.MissingExtraError: envs (the MJX environments) needs ")
    assert line.endswith('which is not installed: pip install "atmom[envs]"'), line


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_reproduce_without_its_extra_stops_before_any_work(tmp_path):
    out = tmp_path / "results"
    proc = run_without(("matplotlib",), """
        import sys
        from experiments import reproduce
        sys.exit(reproduce.main(["--out", sys.argv[1], "--only", "qbchain_clean"]))
    """, str(out))
    assert proc.returncode == 2
    assert last_line(proc.stderr).endswith(
        "error: experiments.reproduce needs matplotlib, which is not installed: "
        'pip install "atmom[experiments]"')
    assert not out.exists()


def test_a_broken_installed_package_keeps_its_own_error():
    # Not a missing extra (the package exists but fails inside): the real error is not hidden.
    from atmom._extras import MissingExtraError, needs_extra

    with pytest.raises(ModuleNotFoundError) as info, needs_extra("bc"):
        raise ModuleNotFoundError("No module named 'flax_internal_helper'",
                                  name="flax_internal_helper")
    assert not isinstance(info.value, MissingExtraError)
    with pytest.raises(MissingExtraError, match=r'pip install "atmom\[bc\]"'), needs_extra("bc"):
        raise ModuleNotFoundError("No module named 'orbax.checkpoint'", name="orbax.checkpoint")
    with pytest.raises(ValueError, match="unknown extra"), needs_extra("gpu"):
        pass


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_missing_lists_what_an_extra_lacks():
    from atmom import _extras

    for extra in _extras.EXTRAS:
        assert _extras.missing(extra) == [], extra  # the dev install has every extra
    proc = run_without(("PIL", "tqdm"), """
        from atmom import _extras
        print(_extras.missing("bc"), _extras.missing("envs"), _extras.missing("experiments"))
    """)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["['tqdm']", "['tqdm']", "['tqdm',", "'Pillow']"]


# --- pyproject.toml declares every import -------------------------------------------------


def _canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _requirement_names(reqs) -> set[str]:
    return {_canonical(re.match(r"[A-Za-z0-9._-]+", r).group(0)) for r in reqs}


def _extra_closure(extra: str) -> set[str]:
    """Distributions an extra installs, following its ``atmom[...]`` self-references."""
    names, todo, seen = set(), [extra], set()
    while todo:
        e = todo.pop()
        if e in seen:
            continue
        seen.add(e)
        for req in PROJECT["optional-dependencies"][e]:
            m = re.match(r"atmom\[([^\]]+)\]", req)
            if m:
                todo.extend(x.strip() for x in m.group(1).split(","))
            else:
                names |= _requirement_names([req])
    return names


def _third_party_imports(path: Path) -> set[str]:
    tops = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            tops |= {a.name.partition(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            tops.add(node.module.partition(".")[0])
    return {t for t in tops if t not in sys.stdlib_module_names and t not in OWN}


@functools.cache
def _installed() -> dict[str, list[str]]:
    return importlib.metadata.packages_distributions()


def _distributions(top: str) -> set[str]:
    dists = _installed().get(top)
    assert dists, f"{top} is imported but no installed distribution provides it"
    return {_canonical(d) for d in dists}


def test_every_import_is_declared():
    core = _requirement_names(PROJECT["dependencies"])
    declared = core.union(*(_extra_closure(e) for e in PROJECT["optional-dependencies"]
                            if e != "reference"))
    undeclared = {}
    for folder in sorted(OWN):
        for path in sorted((ROOT / folder).rglob("*.py")):
            for top in _third_party_imports(path):
                if not _distributions(top) & declared:
                    undeclared.setdefault(top, []).append(str(path.relative_to(ROOT)))
    assert undeclared == {}


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_the_core_modules_import_only_core_dependencies():
    core = _requirement_names(PROJECT["dependencies"])
    # The modules `import atmom` loads, read from a fresh interpreter.
    proc = subprocess.run([sys.executable, "-c", "import sys, atmom; print('\\n'.join(sorted("
                           "m.__file__ for n, m in sys.modules.items() if n.startswith('atmom')"
                           " and getattr(m, '__file__', None))))"],
                          capture_output=True, text=True, cwd=ROOT, env=_env(), timeout=120)
    assert proc.returncode == 0, proc.stderr
    files = [Path(f) for f in proc.stdout.split()]
    assert {f.name for f in files} >= {"__init__.py", "tmomentum.py", "optimizers.py"}
    for f in files:
        for top in _third_party_imports(f):
            assert _distributions(top) & core, f"{f.name} imports {top}, not a core dependency"


def test_extras_layout():
    extras = PROJECT["optional-dependencies"]
    assert _requirement_names(PROJECT["dependencies"]) == {"jax", "optax", "numpy", "scipy"}
    assert {"flax", "orbax-checkpoint", "h5py", "tqdm"} <= _extra_closure("bc")
    assert {"mujoco", "mujoco-mjx", "brax", "h5py"} <= _extra_closure("envs")
    assert _extra_closure("bc") | _extra_closure("envs") <= _extra_closure("experiments")
    assert {"matplotlib", "pillow", "imageio", "imageio-ffmpeg"} <= _extra_closure("experiments")
    # The README's test command installs [dev]: it must bring everything the tests import.
    assert _extra_closure("experiments") | _extra_closure("warp") <= _extra_closure("dev")
    assert "pdoc" in _extra_closure("dev")
    # No requirement may force a JAX newer than the one the project is tested on.
    for req in [*PROJECT["dependencies"], *(r for e in extras.values() for r in e)]:
        m = re.match(r"jax(lib)?\s*>=\s*([\d.]+)", req)
        if m:
            assert tuple(int(x) for x in m.group(2).split(".")) <= (0, 10, 2), req


# --- metadata: license, citation, typing marker, console scripts ----------------------------


def test_license_and_citation_match_the_project():
    import yaml

    import atmom

    assert PROJECT["license"] == "Apache-2.0" and PROJECT["license-files"] == ["LICENSE"]
    text = (ROOT / "LICENSE").read_text()
    assert text.split()[:4] == ["Apache", "License", "Version", "2.0,"]
    assert "TERMS AND CONDITIONS FOR USE, REPRODUCTION, AND DISTRIBUTION" in text
    assert "END OF TERMS AND CONDITIONS" in text
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["cff-version"] == "1.2.0" and cff["type"] == "software"
    assert str(cff["version"]) == PROJECT["version"] == atmom.__version__
    assert cff["license"] == PROJECT["license"]
    paper = cff["preferred-citation"]
    assert paper["title"].startswith("Adaptive t-momentum-based optimization for unknown ratio")
    assert [a["family-names"] for a in paper["authors"]] == ["Ilboudo", "Kobayashi", "Sugimoto"]
    assert paper["year"] == 2021 and "IROS" in paper["conference"]["name"]


def test_typing_marker_ships():
    assert (ROOT / "atmom" / "py.typed").is_file()
    assert "py.typed" in PYPROJECT["tool"]["setuptools"]["package-data"]["atmom"]
    assert "Typing :: Typed" in PROJECT["classifiers"]


# Each console script, the extra it needs and a command line that would do work.
SCRIPTS = {"atmom-export": ("minari", ["demos.hdf5", "--minari", "atmom/demos-v0"])}


def test_console_scripts_are_atmom_commands_of_an_extra():
    assert set(PROJECT["scripts"]) == set(SCRIPTS)
    from atmom import _startup  # the scripts whose start-up it guards (Ctrl-C while importing)

    assert set(_startup.SCRIPTS) == set(SCRIPTS)
    for script, target in PROJECT["scripts"].items():
        # In the wheel: nothing of envs/ or experiments/, which are not installed.
        assert target.startswith("atmom."), (script, target)
        assert SCRIPTS[script][0] in PROJECT["optional-dependencies"]


def test_export_command_runs_the_export(monkeypatch, capsys):
    from atmom import _extras

    monkeypatch.setattr(sys, "argv", ["atmom-export", "--help"])
    with pytest.raises(SystemExit) as info:
        _extras.export_command()
    assert info.value.code == 0
    assert "--minari" in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_console_script_from_the_core_install_fails_in_one_line(script):
    # As after `pip install atmom` with no extra: none of the extras' packages are there.
    extra, argv = SCRIPTS[script]
    blocked = _extras_tops()
    proc = run_without(blocked, f"""
        import sys
        from importlib.metadata import EntryPoint
        sys.argv = [{script!r}, *{argv!r}]
        sys.exit(EntryPoint({script!r}, {PROJECT["scripts"][script]!r}, "console_scripts").load()())
    """)
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert proc.stderr.strip().count("\n") == 0, proc.stderr
    line = proc.stderr.strip()
    assert line.startswith(f"error: {script} needs ") and "minari" in line, line
    assert line.endswith(f'not installed: pip install "atmom[{extra}]"'), line
    assert "flax" not in line  # the export needs only h5py of [bc]


def _extras_tops() -> list[str]:
    from atmom import _extras

    return sorted(_extras.PROVIDED_BY)


# --- the wheel -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> zipfile.ZipFile:
    """The wheel `pip install .` would install, built from a copy of the sources (the build
    writes into the source tree) with every top-level package of the repository in it."""
    src = tmp_path_factory.mktemp("source")
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, src / name)
    for folder in ROOT.iterdir():
        if (folder / "__init__.py").is_file():
            shutil.copytree(folder, src / folder.name,
                            ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    assert {"atmom", "envs", "experiments"} <= {p.name for p in src.iterdir()}
    out = tmp_path_factory.mktemp("wheel")
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w",
                           str(out), str(src)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    (path,) = out.glob("atmom-*.whl")
    return zipfile.ZipFile(path)


@pytest.mark.slow
def test_the_wheel_claims_no_generic_top_level_names(wheel):
    dist_info = f"atmom-{PROJECT['version']}.dist-info"
    tops = {name.split("/")[0] for name in wheel.namelist()} - {dist_info}
    assert "atmom" in tops and not tops & {"envs", "experiments"}
    assert all(top == "atmom" or top.startswith("atmom_") for top in tops), tops
    assert "atmom/py.typed" in wheel.namelist()
    scripts = configparser.ConfigParser()
    scripts.read_string(wheel.read(f"{dist_info}/entry_points.txt").decode())
    assert dict(scripts["console_scripts"]) == PROJECT["scripts"]
    for target in PROJECT["scripts"].values():
        assert target.partition(":")[0].replace(".", "/") + ".py" in wheel.namelist(), target
    metadata = wheel.read(f"{dist_info}/METADATA").decode()
    core = [line.split(": ", 1)[1] for line in metadata.splitlines()
            if line.startswith("Requires-Dist: ") and "extra ==" not in line]
    assert sorted(core) == sorted(PROJECT["dependencies"])


# --- the README's optax example ------------------------------------------------------------


def readme_example() -> str:
    """The Python block of the README's section "At-Adam in an optax chain"."""
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## At-Adam in an optax chain"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.mark.slow
def test_readme_optax_example_runs():
    # Also run by .ci/oldest_deps.sh on the oldest versions pyproject.toml allows.
    proc = subprocess.run([sys.executable, "-c", readme_example()], capture_output=True,
                          text=True, cwd=ROOT, env=_env(), timeout=300)
    assert proc.returncode == 0, proc.stderr
    error = float(re.search(r"error on the true weights: (\S+)", proc.stdout).group(1))
    assert error < 0.02, proc.stdout  # the README says about 0.005 (optax.adam: about 0.09)


# --- the API reference ---------------------------------------------------------------------


@pytest.mark.slow
def test_api_reference_builds_without_warnings(tmp_path):
    # The README's command, as a user runs it; any pdoc warning makes it exit 1.
    proc = subprocess.run([sys.executable, "docs/make_api_docs.py", "--out", str(tmp_path)],
                          capture_output=True, text=True, cwd=ROOT, env=_env(), timeout=300)
    assert proc.returncode == 0, proc.stderr
    index = (tmp_path / "atmom.html").read_text()
    for name in ("at_adam", "t_adam", "dof_factors", "scale_by_at_adam"):
        assert f'id="{name}"' in index, name
    for module in ("optim/optimizers", "optim/tmomentum", "optim/family", "optim/adaterm",
                   "bc/train", "bc/fit", "bc/policy", "bc/data", "bc/checkpoint", "bc/evaluate",
                   "bc/stats", "bc/bcnd", "bc/sharding", "bc/export"):
        assert (tmp_path / "atmom" / f"{module}.html").is_file(), module
    assert not (tmp_path / "atmom" / "_extras.html").exists()


def test_api_reference_fails_on_a_warning(tmp_path):
    sys.path.insert(0, str(ROOT / "docs"))
    try:
        import make_api_docs
    finally:
        sys.path.remove(str(ROOT / "docs"))
    pkg = tmp_path / "badpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text('"""A package whose annotation pdoc cannot resolve."""\n'
                                     "from __future__ import annotations\n\n\n"
                                     "def f(x: NoSuchType) -> int:  # noqa: F821\n"
                                     '    """Doc."""\n    return 0\n')
    sys.path.insert(0, str(tmp_path))
    try:
        problems = make_api_docs.build(tmp_path / "out", ["badpkg"])
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("badpkg", None)
    assert len(problems) == 1 and "NoSuchType" in problems[0]
