site_name: fzascan
site_description: Live QR-code scanning for a lensless Fresnel-zone-aperture camera
docs_dir: docs
# `mkdocs build --strict --site-dir build/site` (.ci/run); build/ is not committed
site_dir: build/site
strict: true
exclude_docs: |
  gen_reference.py
  *.py
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: Light mode
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details
hooks:
  - docs/hooks.py
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          # the fzascan namespace, through the link docs/hooks.py makes (one per package)
          paths: [build/docs]
          options:
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            docstring_style: sphinx
            show_if_no_docstring: false
            filters: ["!^_"]
            # the docstrings' Sphinx roles and ``literals`` as Markdown code spans
            extensions:
              - docs/griffe_roles.py:SphinxRolesAsCode
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - User guide:
      - Getting started: getting-started.md
      - Scanning frames: scanning.md
      - Live scanning: live.md
      - The camera: camera.md
      - Calibration: calibration.md
      - Light and exposure: light.md
      - Fleet and batch: fleet.md
      - Deployment: deployment.md
      - Security and TLS: security.md
      - Running the benchmarks: running-benchmarks.md
  - Reference:
      - Configuration: reference/configuration.md
      - CLI: reference/cli.md
      - HTTP API: reference/api.md
      - Python API: reference/python.md
  - Architecture: architecture.md
  - Benchmarks: benchmarks.md
  - Design decisions: decisions.md
