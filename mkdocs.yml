# The documentation site: `mkdocs serve` (live preview at http://127.0.0.1:8000) or
# `mkdocs build --strict` (into site/; tests/test_docs.py builds it and fails on any warning).
site_name: stigmax
site_description: Vectorized JAX swarm simulation and multi-agent RL for stigmergic robot swarms
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - navigation.indexes
    - content.code.copy
    - search.suggest
    - search.highlight
  palette:
    - scheme: default
      primary: teal
      accent: amber

# Every warning fails a strict build: a page missing from the nav, a link to a page or anchor that
# does not exist, an absolute link.
validation:
  omitted_files: warn
  not_found: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.snippets:
      # `--8<-- "stigmax-example-scenario/..."` includes the example package's real files.
      base_path: [!relative $docs_dir/examples]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            docstring_options:
              ignore_init_summary: true
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_root_toc_entry: true
            show_submodules: false
            show_if_no_docstring: false
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: false
            signature_crossrefs: false

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Architecture: architecture.md
  - Extending: extending.md
  - Scenarios:
      - foraging-v0: scenarios/foraging.md
      - flocking-v0: scenarios/flocking.md
      - search-track-v0: scenarios/search_track.md
      - boxes-v0: scenarios/boxes.md
      - urban-v0: scenarios/urban.md
      - mpe-simple-spread-v0: scenarios/mpe.md
  - Training: training.md
  - Experiments: experiments.md
  - Performance: performance.md
  - Export: export.md
  - Mission Control:
      - Mission Control: mission.md
      - Protocol: protocol.md
  - Robot:
      - The robot stack: robot.md
      - Serial protocol: serial_protocol.md
  - Results:
      - results/README.md
      - Stigmergic foraging: results/stigmergic_foraging/report.md
      - Flocking: results/flocking/report.md
      - Search and track: results/search_track/report.md
      - Modular foraging: results/modular_foraging/report.md
      - Urban swarm: results/urban/report.md
      - MAPPO against JaxMARL (MPE): results/mpe_validation/report.md
      - Foraging seeds (collapse): results/foraging_seeds/README.md
  - API reference:
      - api/index.md
      - core: api/core.md
      - scenarios: api/scenarios.md
      - render and wrappers: api/render-wrappers.md
      - nets and policies: api/nets-policies.md
      - evaluation: api/evaluation.md
      - algos: api/algos.md
      - training: api/training.md
      - experiments: api/experiments.md
      - applications: api/applications.md
