"""The project's shape: no import cycles between its modules, one installed import name."""

import ast
import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    tomllib = None

ROOT = Path(__file__).resolve().parents[1]
# What sits above the runner: the command lines and the several-process driver.
RUNNER_CALLERS = {"stac_brax.cli", "stac_brax.evaluate", "stac_brax.workers"}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[0] == "envs":
        parts = ["stac_brax"] + parts  # installed as stac_brax.envs
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def import_graph() -> dict:
    """module -> the project modules it imports anywhere in its source (function-local imports too)."""
    files = list((ROOT / "stac_brax").rglob("*.py")) + list((ROOT / "envs").rglob("*.py"))
    modules = {_module_name(p): p for p in files}
    graph = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                candidates = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                candidates = [base] + [f"{base}.{alias.name}" for alias in node.names]
            else:
                continue
            targets.update(c for c in candidates if c in modules and c != name)
        graph[name] = targets
    return graph


def test_no_two_modules_import_each_other():
    graph = import_graph()
    assert "stac_brax.runner" in graph and "stac_brax.envs.gym_bridge" in graph
    cycles = set()

    def visit(node, path):
        for nxt in graph[node]:
            if nxt in path:
                cycles.add(frozenset(path[path.index(nxt):]))
            elif len(path) < 12:
                visit(nxt, path + [nxt])

    for start in graph:
        visit(start, [start])
    assert cycles == set(), sorted(sorted(c) for c in cycles)


def test_only_the_drivers_above_it_import_the_runner():
    graph = import_graph()
    assert {name for name, targets in graph.items() if "stac_brax.runner" in targets} == RUNNER_CALLERS


ALGORITHM_MODULES = {"stac_brax.algos.stac", "stac_brax.algos.sac", "stac_brax.algos.tqc", "stac_brax.algos.topsac"}


def test_every_algorithm_lives_in_algos_on_the_shared_skeleton_and_the_drivers_name_none():
    graph = import_graph()
    assert ALGORITHM_MODULES | {"stac_brax.algos.common"} <= set(graph)
    assert not (ROOT / "stac_brax" / "stac.py").exists()
    for name in ALGORITHM_MODULES:  # each builds its Agent with the one update skeleton
        assert "stac_brax.algos.common" in graph[name], name
        assert "build_agent(" in (ROOT / (name.replace(".", "/") + ".py")).read_text(), name
    # The loop, the programs and the drivers reach an algorithm only through the registry.
    for name in ("stac_brax.loop", "stac_brax.compiling", "stac_brax.runner", "stac_brax.run_setup",
                 "stac_brax.workers", "stac_brax.python_loop", "stac_brax.eval_rollouts"):
        assert not graph[name] & ALGORITHM_MODULES, (name, graph[name] & ALGORITHM_MODULES)


# The modules that run any agent: they reach an algorithm and its beta rules only through the
# Agent interface (Agent.rule, Agent.summary_metrics, ...).
GENERIC_MODULES = ("loop", "compiling", "runner", "run_setup", "workers", "python_loop", "eval_rollouts")
RULE_MODULES = {"stac_brax.adaptive_beta", "stac_brax.bandit", "stac_brax.algos.beta_auto",
                "stac_brax.algos.beta_bandit"}


def _code_words(path: Path) -> set:
    """The identifiers, attribute names, keyword names and string constants of a module's code,
    docstrings left out: what its code, not its prose, names."""
    tree = ast.parse(path.read_text())
    docstrings = {id(node.body[0].value) for node in ast.walk(tree)
                  if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
                  and node.body and isinstance(node.body[0], ast.Expr)
                  and isinstance(node.body[0].value, ast.Constant)}
    words = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Name):
            words.add(node.id)
        elif isinstance(node, ast.Attribute):
            words.add(node.attr)
        elif isinstance(node, (ast.FunctionDef, ast.ClassDef, ast.arg, ast.keyword, ast.alias)):
            words.add(getattr(node, "name", None) or getattr(node, "arg", None) or "")
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
            words.add(node.value)
    return words


def test_the_loop_and_the_drivers_name_no_beta_rule():
    graph = import_graph()
    for name in GENERIC_MODULES:
        module = f"stac_brax.{name}"
        assert not graph[module] & RULE_MODULES, (module, graph[module] & RULE_MODULES)
        named = {w for w in _code_words(ROOT / "stac_brax" / f"{name}.py")
                 if "beta" in w.lower() or "bandit" in w.lower() or w == "stac"}
        assert named == set(), (module, sorted(named))


def test_the_beta_rules_are_registered_with_stac_and_config_alike():
    from stac_brax import config
    from stac_brax.algos import stac

    assert tuple(stac.BETA_RULES) == config.BETA_RULES
    assert set(config.BETA_RULE_OPTIONS) == set(config.BETA_RULES)


def test_one_task_registry_owned_by_envs():
    from stac_brax import config, envs
    from stac_brax.envs import gym_v4, tasks

    assert set(config.PRESETS) == set(tasks.TASKS)  # Table 5 has a row for every task, and no other
    assert set(gym_v4.TASKS) == {t.name for t in tasks.TASKS.values() if not t.bridged}
    assert set(envs.BRIDGED_TASKS) == {t.name for t in tasks.TASKS.values() if t.bridged}
    # Reading the registry (and so the config) imports neither JAX nor MuJoCo.
    import subprocess

    code = ("import sys; import stac_brax.config; "
            "print(sorted(m for m in ('jax', 'mujoco', 'brax') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_the_distribution_installs_one_top_level_name_and_the_console_script():
    if tomllib is None:
        return
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    setuptools = project["tool"]["setuptools"]
    assert "py-modules" not in setuptools  # train.py stays a checkout's script
    assert all(p == "stac_brax" or p.startswith("stac_brax.") for p in setuptools["packages"])
    assert setuptools["package-dir"] == {"stac_brax.envs": "envs"}
    assert project["project"]["scripts"] == {"stac-train": "stac_brax.cli:main"}


# What a run directory writes that is state, not results: each may be as large as a replay buffer.
STATE_FILES = ("resume.npz", "resume.msgpack", "worker0.resume.npz", "checkpoint.msgpack", "lock",
               ".resume.npz.k2x8_f.tmp", ".checkpoint.msgpack.a1b2c3.tmp", "worker1.log", "seed0/resume.npz",
               "seed0/.resume.npz.q9z1.tmp")
MAX_TRACKED_BYTES = 2 * 1024 * 1024  # the largest committed figure is about 150 kB


def _git(*args):
    import subprocess

    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None


def test_run_state_under_results_is_never_committed():
    if _git("rev-parse", "--git-dir") is None:
        return  # not a git checkout (an unpacked sdist): nothing to commit from
    paths = [f"results/runs/some-batch/{name}" for name in STATE_FILES]
    ignored = set(_git("check-ignore", "--no-index", *paths).split())
    assert ignored == set(paths), sorted(set(paths) - ignored)


def test_no_tracked_file_is_large():
    listing = _git("ls-files", "-z")
    if listing is None:
        return
    sizes = {name: (ROOT / name).stat().st_size for name in listing.split("\0") if name and (ROOT / name).is_file()}
    assert sizes, "git ls-files listed nothing"
    large = {name: size for name, size in sizes.items() if size > MAX_TRACKED_BYTES}
    assert large == {}, large
