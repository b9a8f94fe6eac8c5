site_name: sphjax
site_description: Differentiable weakly compressible SPH in JAX, reproducing SPH simulations of water flow in a 90° pipe bend
docs_dir: docs
theme:
  name: readthedocs
  navigation_depth: 3
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            show_signature_annotations: false
nav:
  - Home: index.md
  - Getting started:
      - Install and test: install.md
      - Running scenes: running.md
      - Several devices: multi_device.md
      - Outputs: outputs.md
      - Config keys: config.md
      - Notebooks: notebooks.md
      - "Notebook: the bend, end to end": notebooks/bend_walkthrough.md
      - "Notebook: calibration": notebooks/calibration.md
  - The paper's bend:
      - The 90° pipe bend: bend.md
      - Calibrating C_s and C_I: calibration.md
  - The scheme:
      - Design: design.md
      - Readings of the paper: paper.md
      - Open boundaries: open_boundaries.md
      - LES: les.md
  - Measurements:
      - Validation: validation.md
      - Hard cases: hard_cases.md
      - What accuracy costs: accuracy_cost.md
      - Performance: performance.md
  - API reference: api.md
