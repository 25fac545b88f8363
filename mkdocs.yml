site_name: eebench
site_description: Benchmark and profile (V, A, D) compute budgets of flow-matching VLA policies.
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
hooks:
  - scripts/docs_hooks.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true
validation:
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Using eebench:
      - Policies and the Python API: policies.md
      - Profiling: profiling.md
      - Evaluation and benchmarks: evaluation.md
      - Sweeps and clusters: sweeps.md
      - Distillation: distillation.md
      - Results store and reports: results.md
      - Statistics and verdicts: statistics.md
      - Controllers: controllers.md
      - Serving: serving.md
      - The testbed: testbed.md
      - Success in real time: realtime.md
  - Maintaining eebench:
      - Architecture and layers: architecture.md
      - Adding a policy family: adding-a-family.md
      - Adding a benchmark: adding-a-benchmark.md
      - Store schema and migrations: store.md
  - Reference:
      - Command line: reference/cli.md
      - Python API: reference/api.md
      - Changelog: changelog.md
