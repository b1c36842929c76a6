"""Cells and trainings are keyed by what they compute: the parsed config and the code."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from stigmax.experiments import identity
from stigmax.experiments.design import Training
from stigmax.experiments.spec import parse

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs/train/foraging.yaml"


def training(config: Path, name: str = "t", **set_: Any) -> Training:
    return Training(name, str(config), dict(set_), (0,), {})


TEXT = """# a tiny MAPPO config of this test's own
env: foraging-v0
env_config: {num_agents: 4}
algo:
  num_envs: 2
  ent_coef: 0.01
run:
  seed: 0
"""


def test_a_comment_edit_keeps_the_fingerprint_and_a_value_change_does_not(tmp_path: Path) -> None:
    text = TEXT
    plain = tmp_path / "plain.yaml"
    plain.write_text(text)
    commented = tmp_path / "commented.yaml"
    commented.write_text("# a note that changes nothing\n" + text.replace("\n", "  # x\n", 3))
    changed = tmp_path / "changed.yaml"
    changed.write_text(text.replace("ent_coef: 0.01", "ent_coef: 0.02"))
    assert "ent_coef: 0.02" in changed.read_text()
    base = training(plain).fingerprint
    assert training(commented).fingerprint == base
    assert training(changed).fingerprint != base
    # An override that sets what the file already says computes the same thing.
    assert training(plain, **{"algo.ent_coef": 0.01}).fingerprint == base
    assert training(plain, **{"algo.ent_coef": 0.03}).fingerprint != base
    assert training(plain, **{"run.progress": False}).fingerprint == base  # display only


def test_a_code_change_re_keys_cells_and_trainings(monkeypatch: pytest.MonkeyPatch) -> None:
    from test_experiments import tiny_raw

    before = {c.policy: c.cell_id for c in parse(tiny_raw()).cells()}
    fp = training(CONFIG).fingerprint
    real = identity.source_digest

    def edited(path: str) -> str:  # as if the foraging scenario's source had changed
        return "edited" if path.endswith("foraging") else real(path)

    monkeypatch.setattr(identity, "source_digest", edited)
    for cached in (identity.env_code, identity.policy_code, identity.trained_code):
        cached.cache_clear()
    try:
        after = {c.policy: c.cell_id for c in parse(tiny_raw()).cells()}
        assert set(after) == set(before) and all(after[k] != before[k] for k in before)
        assert training(CONFIG).fingerprint != fp  # the env it trains on changed
    finally:
        monkeypatch.undo()
        for cached in (identity.env_code, identity.policy_code, identity.trained_code):
            cached.cache_clear()
    assert {c.policy: c.cell_id for c in parse(tiny_raw()).cells()} == before


def test_two_trainings_of_one_config_share_their_cells() -> None:
    from test_experiments import tiny_raw

    raw = tiny_raw()
    raw["training"] = {
        name: {"config": str(CONFIG), "seeds": [0]} for name in ("first", "same_again")
    }
    raw["studies"] = raw["studies"][:1]
    raw["studies"][0]["factors"] = {"policy": ["first", "same_again", "rules"]}
    exp = parse(raw)
    study = exp.study_cells()
    ids = {sc.labels["policy"]: sc.cell.cell_id for sc in study}
    assert ids["first"] == ids["same_again"] != ids["rules"]
    assert len(exp.cells()) == 2
