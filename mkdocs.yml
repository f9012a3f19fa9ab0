site_name: aleatoric-zoo
site_description: >-
  Datasets, a model zoo of conditional residual densities, an ONNX runtime and TRN estimators
  for deep non-Gaussian aleatoric uncertainty.
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.tabs
    - navigation.sections
    - navigation.top
    - navigation.indexes
    - search.suggest
    - search.highlight
    - content.code.copy
    - toc.follow
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: Light mode

nav:
  - Home:
      - index.md
      - Getting started: getting-started.md
      - Architecture: architecture.md
  - Guides:
      - Datasets: datasets.md
      - Models: models.md
      - Training: training.md
      - Evaluation: evaluation.md
      - Deployment: deployment.md
      - In the loop: estimators.md
      - Adapters: adapters.md
      - Your own map: your-own-map.md
      - Errors and stops: errors.md
  - Results:
      - The paper's tables: tables.md
      - Performance: performance.md
  - API reference:
      - reference/index.md
      - Torch-free half:
          - zoo.core: reference/core.md
          - zoo.errors: reference/errors.md
          - zoo.sim: reference/sim.md
          - zoo.trn: reference/trn.md
          - zoo.data: reference/data.md
          - zoo.metrics: reference/metrics.md
          - zoo.runtime: reference/runtime.md
          - zoo.registry: reference/registry.md
          - zoo.estimators: reference/estimators.md
      - Torch half:
          - zoo.models: reference/models.md
          - zoo.training: reference/training.md
          - zoo.export: reference/export.md
          - zoo.reproduce: reference/reproduce.md

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              ignore_init_summary: true
              warn_unknown_params: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
            show_submodules: false

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite
  - pymdownx.superfences:
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
