site_name: HyNN-Locate
site_description: Indoor localisation of mobile robots from Massive-MIMO CSI, served over HTTP.
docs_dir: docs
strict: true
exclude_docs: |
  *.py
hooks:
  - docs/hooks.py
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - The HTTP API: api.md
  - Deployment: deployment.md
  - The live map: live-map.md
  - Recordings: recordings.md
  - Your own site: real-site.md
  - Benchmarks: benchmarks.md
  - Measurements: measurements.md
  - Result tables: results.md
  - Decisions:
      - decisions/001-per-key-limits.md
      - decisions/002-filter-tuning.md
      - decisions/003-training-defaults.md
      - decisions/004-load-generator.md
      - decisions/005-model-versions.md
      - decisions/006-adaptive-filter.md
      - decisions/007-model-network.md
      - decisions/008-noise-expert.md
      - decisions/009-fix-uncertainty.md
      - decisions/010-tracking-filter.md
      - decisions/011-locate-request-path.md
      - decisions/012-websocket-stream.md
      - decisions/013-live-map-trail.md
      - decisions/014-synthetic-channel.md
      - decisions/015-scale-out.md
      - decisions/016-model-health-nis.md
      - decisions/017-people-in-the-store.md
  - Reference:
      - Overview: reference/index.md
      - The wire protocol: reference/wire.md
      - CSI and bundles: reference/csi.md
      - The service: reference/service.md
      - Clients: reference/clients.md
theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            show_source: false
            show_root_heading: true
            show_submodules: false
            members_order: source
            docstring_style: sphinx
            filters: ["!^_"]
            heading_level: 2
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
