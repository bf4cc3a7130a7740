# `make docs` builds this site into build/site in strict mode (every warning is an error); the
# API reference is generated from the docstrings by mkdocstrings, which reads the installed
# layout (`pldmm.lake` from lake/, `pldmm.cli` from cli/) through `make typecheck-tree`'s links.
site_name: pldmm-offline
site_description: Offline meta-RL with personalized dynamics from a meta-model (PLDMM)
docs_dir: docs
site_dir: build/site
strict: true
nav:
  - Home: index.md
  - User guide: guide.md
  - Task families: families.md
  - Your own dynamics: own-dynamics.md
  - Python API: api.md
  - The lake: lake.md
  - Sweeps and scale: scale.md
  - The report: report.md
  - Claims: claims.md
  - Claims protocol: claims-protocol.md
  - Results: results.md
  - Benchmarks: benchmarks.md
  - Architecture: architecture.md
  - API reference:
      - pldmm (Python API): reference/api.md
      - Pipelines and stages: reference/pipelines.md
      - Task-inference methods: reference/methods.md
      - The method: reference/method.md
      - Task families: reference/families.md
      - Offline meta-RL: reference/omrl.md
      - The lake: reference/lake.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [build/typecheck]
          options:
            docstring_style: sphinx
            members_order: source
            show_source: false
            show_root_heading: true
            heading_level: 2
            filters: ["!^_"]
