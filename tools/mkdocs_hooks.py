"""MkDocs hooks: pages with one source elsewhere are filled in at build time.

- The home page is the README (its links into ``docs/`` made relative to the site).
- The changelog page is CHANGELOG.md.
- The scenario reference page is generated from the pydantic schema, so the page,
  ``viscut scenario --help`` and the code agree.
"""

from __future__ import annotations

from pathlib import Path

MARKER = "<!-- scenario-reference -->"
README_MARKER = "<!-- readme -->"
CHANGELOG_MARKER = "<!-- changelog -->"
ROOT = Path(__file__).resolve().parent.parent


def readme_for_site() -> str:
    """The README with its ``docs/...`` links and images relative to the docs folder, and its
    link to the changelog pointing at the site's changelog page."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    return text.replace("](CHANGELOG.md)", "](changelog.md)").replace("](docs/", "](")


def on_page_markdown(markdown: str, page, config, files) -> str:  # noqa: ARG001 (MkDocs' signature)
    if README_MARKER in markdown:
        markdown = markdown.replace(README_MARKER, readme_for_site())
    if CHANGELOG_MARKER in markdown:
        markdown = markdown.replace(CHANGELOG_MARKER, (ROOT / "CHANGELOG.md").read_text(encoding="utf-8"))
    if MARKER in markdown:
        from viscut.scenario import scenario_reference

        markdown = markdown.replace(MARKER, scenario_reference(markdown=True))
    return markdown
