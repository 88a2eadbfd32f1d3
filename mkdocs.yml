site_name: egotrack
site_description: Automotive target tracking in ego-relative coordinates, after Altendorfer's observable dynamics
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    primary: indigo
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: numpy
            docstring_section_style: table
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            merge_init_into_class: true
            filters: ["!^_"]
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
exclude_docs: |
  examples/*.py
nav:
  - Home: index.md
  - Guide:
      - The paper's study: study.md
      - Architecture: architecture.md
      - Reliability (cache, outputs): reliability.md
      - Discrete transitions: transitions.md
      - Where the paper's equations differ: paper-discrepancies.md
      - Observability: observability.md
      - Real recordings: real-data.md
      - Recording loaders: recordings.md
      - Stone Soup and FilterPy: interop.md
      - Sweeps and Dask: sweeps.md
      - Interacting multiple models: imm.md
      - Bounds, smoothers, matched filters: bounds.md
      - Multi-target tracking: tracking.md
  - API reference:
      - Overview: api/index.md
      - Relative models: api/models.md
      - Filters: api/filters.md
      - Sensors: api/sensors.md
      - Recordings: api/recordings.md
      - Observability and metrics: api/analysis.md
      - Symbolic layer: api/symbolic.md
      - Geometry and settings: api/foundations.md
      - Tracking: api/tracking.md
      - Experiments: api/experiments.md
