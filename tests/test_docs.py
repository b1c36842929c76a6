"""The documentation site builds with ``mkdocs build --strict`` and without a single warning.

Strict mode turns every warning into a failure: a page missing from the nav or a nav entry without
its page, a link to a page or an anchor that does not exist, an absolute link, an included example
file that moved (``pymdownx.snippets`` with ``check_paths``), an API reference that mkdocstrings
cannot resolve. One build, into a temporary directory.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MKDOCS = Path(sys.executable).parent / "mkdocs"


def test_site_builds_strictly_without_warnings(tmp_path: Path) -> None:
    site = tmp_path / "site"
    proc = subprocess.run(
        [str(MKDOCS), "build", "--strict", "--config-file", str(ROOT / "mkdocs.yml"),
         "--site-dir", str(site)],
        cwd=ROOT, capture_output=True, text=True, timeout=900,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},  # Material's banner about MkDocs 2.0
    )  # fmt: skip
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log
    problems = [line for line in log.splitlines() if re.match(r"\s*(WARNING|ERROR)\b", line)]
    assert not problems, "\n".join(problems)

    # The API reference rendered real objects, and the walk-through includes the example's code.
    core = (site / "api" / "core" / "index.html").read_text()
    for anchor in ("stigmax.core.env.MultiAgentEnv", "stigmax.core.registry.load_scenarios",
                   "stigmax.core.policy.register_policy"):  # fmt: skip
        assert f'id="{anchor}"' in core, anchor
    algos = (site / "api" / "algos" / "index.html").read_text()
    assert 'id="stigmax.algos.base.register_algorithm"' in algos
    extending = (site / "extending" / "index.html").read_text()
    assert "GreedyLinePolicy" in extending and "stigmax.scenarios" in extending
    assert (site / "examples" / "stigmax-example-scenario" / "pyproject.toml").is_file()
    for study in ("stigmergic_foraging", "flocking", "search_track", "modular_foraging", "urban"):
        assert (site / "results" / study / "report" / "index.html").is_file(), study
