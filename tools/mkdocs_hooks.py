"""MkDocs hooks: pages with one source elsewhere are filled in at build time.

- The home page is the README (its links into ``docs/`` made relative to the site).
- The scenario reference page is generated from the pydantic schema, so the page,
  ``viscut scenario --help`` and the code agree.
"""

from __future__ import annotations

from pathlib import Path

MARKER = "<!-- scenario-reference -->"
README_MARKER = "<!-- readme -->"
ROOT = Path(__file__).resolve().parent.parent


def readme_for_site(repo_url: str = "") -> str:
    """The README with its ``docs/...`` links and images relative to the docs folder, and its
    links to other files of the repository pointing into the repository."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    return text.replace("](CHANGELOG.md)", f"]({repo_url.rstrip('/')}/blob/main/CHANGELOG.md)").replace("](docs/", "](")


def on_page_markdown(markdown: str, page, config, files) -> str:  # noqa: ARG001 (MkDocs' signature)
    if README_MARKER in markdown:
        markdown = markdown.replace(README_MARKER, readme_for_site(config["repo_url"] or ""))
    if MARKER in markdown:
        from viscut.scenario import scenario_reference

        markdown = markdown.replace(MARKER, scenario_reference(markdown=True))
    return markdown
