"""The import graph has no upward edge (data flows spec -> HLM -> synthesis -> learning -> verification -> ICRL -> shells).

Every import counts, including those inside functions (lazy imports): the
graph is read from the source with `ast`, not from what happens to be
loaded.  The core (spec, hlm, synthesis, verify, mdp, properties) imports
nothing from environments, learners, backends, the loop, the run directory,
the report or the CLI; environments import neither learners nor verifiers.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "vcrl"

CORE = ("vcrl.spec", "vcrl.hlm", "vcrl.synthesis", "vcrl.verify", "vcrl.mdp", "vcrl.properties")
SHELLS = (
    "vcrl.envs",
    "vcrl.executors",
    "vcrl.learn",
    "vcrl.backends",
    "vcrl.icrl",
    "vcrl.rundir",
    "vcrl.experiment",
    "vcrl.report",
    "vcrl.cli",
)
#: module prefix -> prefixes it must never import
FORBIDDEN = {
    **{
        core: SHELLS
        + ("matplotlib", "rich", "jax", "flax", "optax", "gymnasium", "minigrid", "torch", "stable_baselines3", "ray")
        for core in CORE
    },
    "vcrl.envs": (
        "vcrl.learn",
        "vcrl.verify",
        "vcrl.hlm",
        "vcrl.synthesis",
        "vcrl.backends",
        "vcrl.icrl",
        "vcrl.executors",
        "vcrl.rundir",
        "vcrl.experiment",
        "vcrl.report",
        "vcrl.cli",
        "matplotlib",
        "rich",
    ),
    "vcrl.learn": (
        "vcrl.envs",
        "vcrl.verify",
        "vcrl.backends",
        "vcrl.icrl",
        "vcrl.executors",
        "vcrl.rundir",
        "vcrl.experiment",
        "vcrl.report",
        "vcrl.cli",
        "matplotlib",
        "rich",
    ),
    "vcrl.icrl": (
        "vcrl.envs",
        "vcrl.backends",
        "vcrl.executors",
        "ray",
        "vcrl.rundir",
        "vcrl.experiment",
        "vcrl.report",
        "vcrl.cli",
        "jax",
        "flax",
        "optax",
        "gymnasium",
        "minigrid",
        "torch",
        "stable_baselines3",
        "matplotlib",
        "rich",
    ),
    "vcrl.backends": (
        "vcrl.executors",
        "vcrl.rundir",
        "vcrl.experiment",
        "vcrl.report",
        "vcrl.cli",
        "matplotlib",
        "rich",
    ),
    "vcrl.rundir": ("vcrl.envs", "vcrl.learn", "vcrl.backends", "vcrl.experiment", "vcrl.report", "vcrl.cli"),
    # the executors run tasks on a backend they are given a recipe for: no environment, learner or shell code
    "vcrl.executors": (
        "vcrl.envs",
        "vcrl.learn",
        "vcrl.backends",
        "vcrl.rundir",
        "vcrl.experiment",
        "vcrl.report",
        "vcrl.cli",
        "jax",
        "matplotlib",
        "rich",
    ),
}


def module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports(path: Path) -> set[str]:
    """Every module `path` imports, anywhere in the file (absolute names; relative imports resolved)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    here = module_name(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1])
                mod = f"{base}.{node.module}" if node.module else base
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)  # `from vcrl import learn` imports vcrl.learn
    return out


def graph() -> dict[str, set[str]]:
    return {module_name(p): imports(p) for p in sorted(PACKAGE.rglob("*.py"))}


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def violations(g: dict[str, set[str]]) -> list[str]:
    bad = []
    for mod, deps in g.items():
        for prefix, banned in FORBIDDEN.items():
            if not _within(mod, prefix):
                continue
            for dep in deps:
                if any(_within(dep, b) for b in banned) and not _within(dep, prefix):
                    bad.append(f"{mod} imports {dep}")
    return sorted(set(bad))


def test_no_upward_import():
    assert violations(graph()) == []


def test_the_checker_sees_lazy_and_relative_imports(tmp_path, monkeypatch):
    """Negative control: an upward import inside a function, or a relative one, is caught."""
    pkg = tmp_path / "vcrl"
    (pkg / "verify").mkdir(parents=True)
    (pkg / "envs").mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "verify" / "__init__.py").write_text("")
    (pkg / "verify" / "bad.py").write_text("def f():\n    from vcrl.envs.layout import Layout\n    return Layout\n")
    (pkg / "envs" / "__init__.py").write_text("")
    (pkg / "envs" / "worse.py").write_text("from ..learn import ppo\n")
    monkeypatch.setattr(__import__(__name__), "PACKAGE", pkg)
    found = violations(graph())
    assert "vcrl.verify.bad imports vcrl.envs.layout" in found
    assert "vcrl.envs.worse imports vcrl.learn" in found


@pytest.mark.parametrize("core", CORE)
def test_core_modules_exist(core):
    """The rules above name real modules (a renamed package must not silently escape them)."""
    g = graph()
    assert any(_within(m, core) for m in g), core
