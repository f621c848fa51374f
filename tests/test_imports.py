"""Imports run one way (docs/ARCHITECTURE.md): api -> domain -> pipeline -> core, nutrient_db ->
core, and only the command line and the app factory wire the parts together. Every import of a
project module, lazy ones inside functions included, must be one its layer allows."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("core", "server", "nutrient_db", "client_sim", "models")
EVERYTHING = ("core", "server", "nutrient_db", "client_sim", "models")
# What wires the parts together: nothing below it may import it.
WIRING = ("server.api", "server.ui", "server.app", "server.cli", "server.stereo_cli", "server.migrations")
# Module prefix -> (the project modules it may import, those of them it may not); the longest
# matching prefix rules. The server's domain modules (ingest, processing, results, ...) are
# "server" less its wiring.
RULES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "core": (("core",), ()),
    "server.pipeline": (("core", "server.pipeline"), ()),
    "nutrient_db": (("core", "nutrient_db"), ()),
    "client_sim": (("core", "client_sim", "server.pipeline"), ()),
    "models": (("core", "models", "client_sim", "server.pipeline"), ()),
    "server": (("core", "server"), WIRING),
    "server.api": (
        ("core", "server"),
        ("server.ui", "server.app", "server.cli", "server.stereo_cli", "server.migrations"),
    ),
    # The researchers' pages call the API's handlers for pictures and exports.
    "server.ui": (("core", "server"), ("server.app", "server.cli", "server.stereo_cli", "server.migrations")),
    "server.app": (("core", "server", "nutrient_db"), ("server.cli", "server.stereo_cli", "server.migrations")),
    "server.migrations": (("core", "server.db", "server.settings", "nutrient_db.models"), ()),
    "server.stereo_cli": (("core", "server.pipeline"), ()),
    # The command line wires everything.
    "server.cli": (EVERYTHING, ()),
    "nutrient_db.cli": (EVERYTHING, ()),
    "client_sim.cli": (EVERYTHING, ()),
    "models.cli": (EVERYTHING, ()),
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), filename=str(path))
    here = _module_name(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
            out.append((node.lineno, base))
    return [(line, name) for line, name in out if name.split(".")[0] in PACKAGES]


def _rule(module: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    matches = [p for p in RULES if module == p or module.startswith(p + ".")]
    return RULES[max(matches, key=len)]


def _under(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == a or name.startswith(a + ".") for a in prefixes)


def _allows(rule: tuple[tuple[str, ...], tuple[str, ...]], name: str) -> bool:
    allowed, forbidden = rule
    return _under(name, allowed) and not _under(name, forbidden)


def test_every_import_runs_the_way_the_layers_allow():
    wrong = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            module = _module_name(path)
            allowed = _rule(module)
            wrong += [
                f"{path.relative_to(ROOT)}:{line} imports {name}"
                for line, name in _imports(path)
                if not _allows(allowed, name)
            ]
    assert not wrong, "imports against the layers of docs/ARCHITECTURE.md:\n" + "\n".join(wrong)


def test_the_rules_catch_an_import_the_wrong_way(tmp_path):
    # The pipeline may not reach up into the server's storage; the check must see it.
    assert not _allows(_rule("server.pipeline.run"), "server.db.models")
    assert not _allows(_rule("core.camera"), "server.pipeline.inputs")
    assert not _allows(_rule("nutrient_db.repository"), "server.db.session")
    assert _allows(_rule("server.cli"), "client_sim.run")
    assert not _allows(_rule("server.processing"), "server.api.deps")  # the domain may not reach the routers
    assert _allows(_rule("server.api.meals"), "server.meals")
    assert not _allows(_rule("server.api.captures"), "server.ui.routes")  # the API does not know its pages
    assert _allows(_rule("server.ui.routes"), "server.api.captures")
