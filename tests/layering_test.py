"""qdray's modules depend on each other one way: the core (environments, TD3, replay buffer,
archive, selection, rollouts, config, the drivers' report) -> loop -> distributed -> experiment ->
sweep -> cli, with the ES family (es) beside the loop, tracking used by experiment and sweep
only, and analysis and bench beside them. Imports inside functions count too."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "qdray"
CORE = (
    "archive",
    "checkpoint",
    "config",
    "envs",
    "memory",
    "mlp",  # the ME-ES code's policy network: numpy and torch, which render replays too
    "paper",
    "plots",
    "policies",  # plays a checkpoint's actors: core parts only, like render
    "render",
    "replay",
    "report",  # what both drivers report: below the loop and es, so neither imports the other
    "rollout",
    "selection",
    "step",
    "summary",  # a summary file's paths: json and pathlib alone
    "td3",
)
ABOVE_CORE = (
    "loop",
    "es",
    "distributed",
    "experiment",
    "sweep",
    "cli",
    "tracking",
    "analysis",
    "bench",
)
#: What each part of the package may not import.
FORBIDDEN = {
    **{name: ABOVE_CORE for name in CORE},
    "loop": ("es", "distributed", "experiment", "sweep", "cli", "tracking", "analysis", "bench"),
    # The ES family sits beside the loop, its sibling: what both drivers share is in the core
    # (qdray.report), and its Ray workers are its own (qdray.es.distributed), so it needs
    # neither QD-TD3's driver and parts nor its actors.
    "es": ("loop", "distributed", "experiment", "sweep", "cli", "tracking", "analysis", "bench"),
    "distributed": ("es", "experiment", "sweep", "cli", "tracking", "analysis", "bench"),
    "tracking": ("loop", "es", "distributed", "experiment", "sweep", "cli", "analysis", "bench"),
    "experiment": ("sweep", "cli", "analysis", "bench"),
    "sweep": ("cli", "analysis", "bench"),
    "analysis": ("loop", "es", "distributed", "experiment", "sweep", "cli", "bench"),
    "bench": ("experiment", "sweep", "cli", "analysis"),
    "cli": (),  # the top: it may import any part
}


#: Libraries the core and the loop never import: they run in process, without a cluster or a
#: tracking store (and qdray.cli is above them all, FORBIDDEN says).
SERVICES = ("ray", "mlflow")


def _part(path: Path) -> str:
    return path.relative_to(PACKAGE).parts[0].removesuffix(".py")


def _top_level_imports(path: Path) -> set[str]:
    """Every package the module at ``path`` imports (``mlflow.tracking``: mlflow)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module.split(".")[0])
        elif isinstance(node, ast.Import):
            found |= {a.name.split(".")[0] for a in node.names}
    return found


def _qdray_imports(path: Path) -> set[str]:
    """The parts of qdray that the module at ``path`` imports (``qdray.envs.point_maze``: envs)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        for name in names:
            parts = name.split(".")
            if parts[0] == "qdray" and len(parts) > 1:
                found.add(parts[1])
    return found


MODULES = sorted(p for p in PACKAGE.rglob("*.py") if _part(p) in FORBIDDEN)


def test_every_part_of_the_package_has_a_rule():
    parts = {_part(p) for p in PACKAGE.rglob("*.py")} - {"__init__"}
    assert parts == set(FORBIDDEN)


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_imports_go_one_way(path):
    wrong = _qdray_imports(path) & set(FORBIDDEN[_part(path)])
    assert not wrong, f"{path.relative_to(PACKAGE)} imports {sorted(wrong)}"


@pytest.mark.parametrize(
    "path",
    [
        p
        for p in MODULES
        if _part(p) in (*CORE, "loop") or (_part(p) == "es" and p.name != "distributed.py")
    ],
    ids=lambda p: str(p.relative_to(PACKAGE)),
)
def test_the_core_and_the_loop_need_no_cluster_or_store(path):
    wrong = _top_level_imports(path) & set(SERVICES)
    assert not wrong, f"{path.relative_to(PACKAGE)} imports {sorted(wrong)}"
