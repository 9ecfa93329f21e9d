"""MkDocs hooks: the scenario reference page is filled from the pydantic schema at build time,
so the page, ``viscut scenario --help`` and the code have one source."""

from __future__ import annotations

MARKER = "<!-- scenario-reference -->"


def on_page_markdown(markdown: str, page, config, files) -> str:  # noqa: ARG001 (MkDocs' signature)
    if MARKER not in markdown:
        return markdown
    from viscut.scenario import scenario_reference

    return markdown.replace(MARKER, scenario_reference(markdown=True))
