"""The README is a user's guide: its settings table is generated from the settings themselves."""

from pathlib import Path

from app.settings import Settings, settings_table

README = Path(__file__).resolve().parents[1] / "README.md"


def test_the_readme_settings_table_is_the_generated_one():
    text = README.read_text()
    begin, end = "<!-- settings:begin -->\n", "\n<!-- settings:end -->"
    assert begin in text and end in text, "the README lost its settings markers"
    table = text[text.index(begin) + len(begin) : text.index(end)]
    assert table == settings_table(), (
        "README.md's settings table is stale: paste the output of "
        "python -c 'from app.settings import settings_table; print(settings_table())'"
    )
    for name in Settings.model_fields:
        assert f"`PROCAB_{name.upper()}`" in table


def test_the_readme_stays_a_guide():
    lines = README.read_text().splitlines()
    assert len(lines) <= 300
    assert any("make run" in line for line in lines) and any("make test" in line for line in lines)
