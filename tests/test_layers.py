"""The package's import contracts (``[tool.importlinter]`` in ``pyproject.toml``: the layers and the
independence of the scenarios), checked by import-linter's Python API inside the suite, as
``make lint``'s ``lint-imports`` checks them."""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Any

import pytest
from importlinter import configuration
from importlinter.application import use_cases

configuration.configure()  # what importlinter.api and the lint-imports command do first

ROOT = Path(__file__).resolve().parents[1]


def broken_contracts(config: Path) -> dict[str, str]:
    """``{contract name: what breaks it}`` for every contract of ``config`` that is not kept."""
    use_cases._register_built_in_contract_types()  # what lint_imports does before reading contracts
    report = use_cases.create_report(use_cases.read_user_options(str(config)), cache_dir=None)
    broken = {
        name: f"invalid options: {err}" for name, err in report.invalid_contract_options.items()
    }
    for contract, check in report.get_contracts_and_checks():
        if not check.kept:
            broken[contract.name] = _describe(check.metadata)
    return broken


def _describe(metadata: dict[str, Any]) -> str:
    """The offending imports of a broken layers or independence contract, one per line."""
    lines = []
    # layers: invalid_dependencies[].routes[].chain[]; independence: invalid_chains[].chains[].chain[]
    for dep in metadata.get("invalid_dependencies", []) + metadata.get("invalid_chains", []):
        routes = dep.get("routes") or dep.get("chains") or []
        for route in routes:
            links = [
                f"{link['importer']} -> {link['imported']} "
                f"(line {', '.join(map(str, link.get('line_numbers', ())))})"
                for link in route.get("chain", [])
            ]
            lines.append(", then ".join(links))
        if not routes:
            lines.append(repr(dep))
    return "\n".join(lines) or repr(metadata)


def test_the_package_keeps_its_import_contracts() -> None:
    options = use_cases.read_user_options(str(ROOT / "pyproject.toml"))
    names = {c["name"] for c in options.contracts_options}
    assert {"stigmax layers", "scenarios are independent of each other"} <= names
    broken = broken_contracts(ROOT / "pyproject.toml")
    assert not broken, "broken import contracts:\n" + "\n".join(
        f"* {name}:\n{textwrap.indent(why, '    ')}" for name, why in broken.items()
    )


def test_a_broken_contract_is_named_with_its_import(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The check above is not vacuous: a package whose low layer imports its high one breaks a
    layers and an independence contract, and the report names each with the import; the kept
    contract is not reported."""
    pkg = tmp_path / "layertoy"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "high.py").write_text("X = 1\n")
    (pkg / "low.py").write_text("from layertoy import high\n")
    config = tmp_path / "pyproject.toml"
    config.write_text(
        textwrap.dedent(
            """
            [tool.importlinter]
            root_package = "layertoy"

            [[tool.importlinter.contracts]]
            name = "toy layers"
            type = "layers"
            layers = ["layertoy.high", "layertoy.low"]

            [[tool.importlinter.contracts]]
            name = "toy independence"
            type = "independence"
            modules = ["layertoy.high", "layertoy.low"]

            [[tool.importlinter.contracts]]
            name = "toy kept"
            type = "forbidden"
            source_modules = ["layertoy.high"]
            forbidden_modules = ["layertoy.low"]
            """
        )
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    broken = broken_contracts(config)
    assert sorted(broken) == ["toy independence", "toy layers"]
    for why in broken.values():
        assert why == "layertoy.low -> layertoy.high (line 1)", why
