site_name: viscut
site_description: Vision-based cutting control of deformable objects
docs_dir: docs
site_dir: site
theme:
  name: material
nav:
  - Home: index.md
  - Design: design.md
  - What a run does: run.md
  - Results: results.md
  - Running on your arm: hardware.md
  - Robustness studies: sweeps.md
  - Command line and scenarios: cli.md
  - Scenario reference: scenario.md
  - How it works inside: internals.md
  - Benchmarks: benchmarks.md
  - Testing: testing.md
  - API reference: api.md
  - Changelog: changelog.md
hooks:
  - tools/mkdocs_hooks.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            show_source: false
            docstring_style: sphinx
            show_root_heading: false
            members_order: source
markdown_extensions:
  - pymdownx.superfences:
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format
  - tables
  - admonition
  - toc:
      permalink: true
