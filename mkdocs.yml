site_name: torchrl_mbrl / sb3_mbrl
site_description: >-
  Model-based RL for small interaction budgets: PETS as a TorchRL planner, MBPO as a
  stable-baselines3 SAC, PILCO with moment matching.
repo_name: torchrl_mbrl
docs_dir: docs
site_dir: site
strict: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  # system fonts: no request to Google Fonts (offline builds, privacy)
  font: false
  features:
    - navigation.sections
    - navigation.top
    - search.suggest
    - search.highlight
    - content.code.copy
  palette:
    - scheme: default
      primary: indigo

hooks:
  - docs/hooks.py

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            extensions:
              - docs/griffe_options.py:ConfigOptions
            # torchrl_mbrl follows TorchRL (Google style); the sb3_mbrl pages override this
            # with SB3's Sphinx `:param x:` style.
            docstring_style: google
            docstring_section_style: table
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_object_full_path: false
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            members_order: source
            show_if_no_docstring: true
            filters: ["!^_"]
            merge_init_into_class: true
            heading_level: 2
            inherited_members: false

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Architecture: architecture.md
  - Guides:
      - From SAC to MBPO: guides/sac-to-mbpo.md
      - Tasks and envs: guides/tasks.md
      - PETS in a TorchRL pipeline: guides/pets-torchrl.md
      - PILCO: guides/pilco.md
      - World models: guides/world-models.md
      - The three lenses: guides/lenses.md
      - Saving, loading and trust: guides/saving.md
      - Sweeps and clusters: guides/sweeps.md
  - Results:
      - About the results: results/index.md
      - Smoke suite: results/smoke.md
      - PETS: results/pets.md
      - MBPO: results/mbpo.md
      - PILCO: results/pilco.md
  - API reference:
      - Overview: reference/index.md
      - Tasks and envs: reference/envs.md
      - World models: reference/models.md
      - Planners: reference/planners.md
      - PETS trainer: reference/pets.md
      - Learned terminal values: reference/value.md
      - PILCO: reference/pilco.md
      - Run infrastructure: reference/infrastructure.md
      - Sweeps: reference/sweep.md
      - sb3_mbrl (MBPO): reference/sb3_mbrl.md

exclude_docs: |
  *.py
