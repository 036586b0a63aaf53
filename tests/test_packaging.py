"""Packaging matches the layers: the core installs and imports without the service's dependencies (fast)."""

import os
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import lgbnd

tomllib = pytest.importorskip("tomllib")  # Python >= 3.11

ROOT = Path(__file__).resolve().parents[1]
SERVICE_ONLY = (
    "fastapi",
    "uvicorn",
    "redis",
    "mcap",
    "mcap-protobuf-support",
    "foxglove-schemas-protobuf",
    "prometheus-client",
    "swagger-ui-bundle-v2",
)
SERVICE_MODULES = ("lgbnd_service", "fastapi", "uvicorn", "redis", "mcap", "foxglove_schemas_protobuf", "prometheus_client")


def _run(code: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)


def test_the_core_distribution_does_not_require_the_service():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = {d.split(">")[0].split("=")[0].split("[")[0].strip().lower() for d in project["dependencies"]}
    assert not names & set(SERVICE_ONLY), names & set(SERVICE_ONLY)
    extra = {d.split(">")[0].split("=")[0].strip().lower() for d in project["optional-dependencies"]["service"]}
    assert set(SERVICE_ONLY) <= extra
    assert "service" in (ROOT / "Makefile").read_text().split("pip install -qq -e ./client -e '.[")[1].split("]")[0]


def test_importing_the_core_never_imports_the_service():
    modules = [m.name for m in pkgutil.walk_packages(lgbnd.__path__, "lgbnd.")
               if not m.name.startswith("lgbnd.sim") and not m.name.endswith("__main__")]  # __main__ runs the CLI
    code = (
        f"import importlib, sys\nfor m in {modules!r}:\n    importlib.import_module(m)\n"
        f"print(sorted(m for m in sys.modules if m.split('.')[0] in {SERVICE_MODULES!r}))"
    )
    out = _run(code)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_a_service_command_without_the_extra_says_which_extra_in_one_line():
    code = (
        "import importlib.abc, sys\n"
        "class NoFastAPI(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] == 'fastapi':\n"
        "            raise ModuleNotFoundError(f'No module named {name!r}', name=name)\n"
        "sys.meta_path.insert(0, NoFastAPI())\n"
        "from lgbnd.cli import build_parser, main\n"
        "parser, unavailable = build_parser()\n"
        "print(parser.format_help())\n"
        "sys.exit(main(['serve']))"
    )
    out = _run(code)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1, out.stderr
    assert "lgbnd serve: error: needs the 'service' extra" in lines[0] and "pip install 'lgbnd[service]'" in lines[0]
    # --help lists the core's commands only, and one line for the rest
    usage = out.stdout.split("positional arguments")[0]
    assert "plan" in usage and not any(c in usage for c in ("serve", "worker", "replay")), out.stdout
    assert "not available here: " in out.stdout and "pip install 'lgbnd[service]'" in out.stdout, out.stdout


def test_each_subpackage_imports_only_those_below_it():
    """cli -> learn -> sim -> plan -> model: no import (lazy ones included) runs up this order, and none
    leaves ``lgbnd`` for ``lgbnd_service``."""
    import ast

    order = ("model", "plan", "sim", "learn", "cli")
    wrong = []
    for path in sorted((ROOT / "lgbnd").rglob("*.py")):
        parts = path.relative_to(ROOT / "lgbnd").parts
        here = order.index(parts[0]) if len(parts) > 1 and parts[0] in order else None
        for node in ast.walk(ast.parse(path.read_text())):
            names = [node.module] if isinstance(node, ast.ImportFrom) and node.module and not node.level else (
                [a.name for a in node.names] if isinstance(node, ast.Import) else [])
            for name in names:
                top = name.split(".")
                if top[0] == "lgbnd_service":
                    wrong.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {name}")
                elif (top[0] == "lgbnd" and len(top) > 1 and top[1] in order and here is not None
                      and order.index(top[1]) > here):
                    wrong.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {name}")
    assert not wrong, "\n".join(wrong)
    top_level = [p.name for p in (ROOT / "lgbnd").glob("*.py")]
    assert len(top_level) <= 8, top_level
