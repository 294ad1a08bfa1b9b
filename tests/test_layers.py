"""The layers hold (bnsp_pyro <- models <- inference <- benchmarks, notebooks) and the models hold learned
parameters only: every forecast-time choice is the forecast policy's (``inference.policy``)."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BANNED = {"bnsp_pyro": ("models", "inference", "benchmarks"), "models": ("inference", "benchmarks"),
          "inference": ("benchmarks",)}


def _imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text())
    names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    return names + [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module and not n.level]


@pytest.mark.parametrize("package", sorted(BANNED))
def test_no_module_imports_a_layer_above_its_own(package):
    for f in sorted((REPO / package).rglob("*.py")):
        bad = [m for m in _imports(f) if m.split(".")[0] in BANNED[package]]
        assert not bad, f"{f.relative_to(REPO)} imports {bad}"


def test_the_models_hold_learned_parameters_only():
    """No buffer (a forecast-time choice once lived in buffers); the parameters are what SVI trains."""
    from models.bnsp import BNSP
    from models.goal_sampler import GoalSampler

    for m in (BNSP(), GoalSampler()):
        assert not list(m.named_buffers()), type(m).__name__


def test_the_clis_do_not_import_each_others_internals():
    clis = ("svi", "predict", "evaluate", "diagnostics", "baselines")
    for name in clis:
        mods = _imports(REPO / "inference" / f"{name}.py")
        other = [m for m in mods if m.startswith("inference.") and m.split(".")[1] in clis and m.split(".")[1] != name]
        assert not other, f"inference/{name}.py imports {other}"
