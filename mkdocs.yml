site_name: ace_torchrl
site_description: ACE-D (MADDPG + Experience Screening + Adaptive Weighting) as drop-in TorchRL components
repo_name: ace_torchrl
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
    - navigation.top

nav:
  - Home: index.md
  - Components:
      - Experience Screening: components/screening.md
      - Adaptive Weighting: components/adaptive_weighting.md
      - Dynamic environments: components/envs.md
      - The change hook: components/change_hook.md
      - Metrics: components/metrics.md
  - Experiments:
      - The CLI: cli.md
      - Protocol and reports: protocol.md
      - VMAS vs mpe2: fidelity.md
      - Results: results.md
      - Performance: performance.md
  - BenchMARL: benchmarl.md
  - Installation and versions: install.md
  - Development: development.md
  - API reference: api.md
  - Changelog: changelog.md

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            docstring_options:
              # the docstrings document related parameters together ("a, b: ..."), and
              # their types are in the signatures
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            heading_level: 2
            members_order: source
            separate_signature: true
            show_signature_annotations: true
            filters: ["!^_"]
