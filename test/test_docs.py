"""The README's parameter tables are the ones the config dataclasses generate."""

from conftest import REPO
from cvdsfm_ros.paramdoc import BEGIN, END, render_markdown


def test_readme_parameters_up_to_date():
    """Regenerate with: python -m cvdsfm_ros.paramdoc (and paste between the markers)."""
    text = (REPO / 'README.md').read_text()
    assert BEGIN in text and END in text
    current = text[text.index(BEGIN):text.index(END) + len(END)]
    assert current == render_markdown()
