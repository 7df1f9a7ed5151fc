# The documentation site: `pip install -e ".[docs]"`, then `mkdocs serve` (live, http://127.0.0.1:8000)
# or `mkdocs build --strict` (into site/). tests/test_docs.py builds it in strict mode and renders a page.
site_name: cdsm-casadi
site_description: Curve-induced dynamical systems on manifolds with CasADi, IPOPT and generated C
docs_dir: docs
site_dir: site
# a site that works from file:// as well as from a server (the test opens it from disk)
use_directory_urls: false
exclude_docs: |
  hooks/
hooks:
  - docs/hooks/cdsm_docs.py
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
  nav:
    omitted_files: warn
    not_found: warn

theme:
  name: material
  # no web fonts: the site renders offline (system fonts)
  font: false
  palette:
    primary: indigo
    accent: deep orange
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            docstring_options:
              warn_missing_types: false     # shapes and units are stated in words (STYLE.md)
            extensions:
              - docs/hooks/griffe_docstrings.py:LibraryDocstrings
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            merge_init_into_class: true
            show_signature_annotations: false
            separate_signature: true
            line_length: 100

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight:
      use_pygments: true
  - pymdownx.superfences
  - pymdownx.inlinehilite
  - pymdownx.details

nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - The method: method.md
  - Topics:
      - Several curves: curves.md
      - Timing: timing.md
      - Variable damping: damping.md
      - Passive control: passive.md
      - Obstacles: obstacles.md
      - Deployment in C: deploy.md
  - Robots:
      - Franka Panda: franka.md
      - Mobile manipulator: mobile.md
  - Benchmarks: benchmarks.md
  - CLI: cli.md
  - API reference:
      - api/index.md
      - api/core.md
      - api/geometry.md
      - api/curves.md
      - api/symbolic.md
      - api/execution.md
      - api/evaluators.md
      - api/extensions.md
      - api/frontends.md
  - Project:
      - What is where: layout.md
      - Design notes: design.md
      - Tests: tests.md
