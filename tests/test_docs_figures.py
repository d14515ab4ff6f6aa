"""The demo's figures and pictures in the docs are today's (`python -m scheduler.demo.docs_figures`).

The fast simulator's episode for the demo's seed is deterministic: recomputed here, it must equal
what docs/img/demo-figures.json recorded when the pictures were made. The live demo's figures
follow wall-clock timing, so they are not reproduced; docs/demo.md must quote exactly what the JSON
recorded, and the pictures must be the ones that run drew (their SHA-256)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from scheduler.demo import docs_figures as df


@pytest.fixture(scope="module")
def simulator_today() -> dict[str, object]:
    return df.simulator_figures()


def test_the_docs_show_todays_demo(simulator_today: dict[str, object]) -> None:
    assert df.problems(simulator_today) == []
    recorded = json.loads(df.FIGURES_JSON.read_text(encoding="utf-8"))
    # The README's picture is the recorded run's map.
    readme = (df.ROOT / "README.md").read_text(encoding="utf-8")
    assert "](docs/img/demo-map.png)" in readme
    assert set(recorded["pictures"]) == {"demo-map.png", "demo-timeline.png"}


@pytest.fixture
def copied_docs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The module pointed at a copy of docs/img and docs/demo.md, to alter."""
    img = tmp_path / "img"
    shutil.copytree(df.IMG, img)
    shutil.copyfile(df.DEMO_MD, tmp_path / "demo.md")
    monkeypatch.setattr(df, "IMG", img)
    monkeypatch.setattr(df, "FIGURES_JSON", img / "demo-figures.json")
    monkeypatch.setattr(df, "DEMO_MD", tmp_path / "demo.md")
    return tmp_path


def test_a_changed_simulator_figure_is_caught(copied_docs: Path, simulator_today: dict[str, object]) -> None:
    changed = {**simulator_today, "tasks_completed": int(str(simulator_today["tasks_completed"])) - 1}
    found = df.problems(changed)
    assert len(found) == 1
    assert found[0].startswith("the fast simulator's tasks_completed is")


def test_a_hand_edited_paragraph_and_a_replaced_picture_are_caught(
    copied_docs: Path, simulator_today: dict[str, object]
) -> None:
    text = df.DEMO_MD.read_text(encoding="utf-8")
    df.DEMO_MD.write_text(text.replace("Completion ", "Completion about ", 1), encoding="utf-8")
    (df.IMG / "demo-timeline.png").write_bytes(b"\x89PNG\r\n\x1a\nnot that run")
    assert df.problems(simulator_today) == [
        "docs/demo.md's figures paragraph is not the one demo-figures.json renders",
        "docs/img/demo-timeline.png is not the picture of the recorded run",
    ]


def test_the_block_is_replaced_in_place() -> None:
    text = "before\n<!-- docs-figures:demo (note) -->\nold\n<!-- /docs-figures:demo -->\nafter\n"
    new = df.replace_block(text, "new\n")
    assert new == "before\n<!-- docs-figures:demo (note) -->\nnew\n<!-- /docs-figures:demo -->\nafter\n"
    assert df.block_of(new) == "new\n"
    with pytest.raises(df.DocsFiguresError):
        df.replace_block("no block here\n", "x")
