site_name: navcmpo
site_description: NavCMPO toolkit - critic-guided MeanFlow policies for mapless RGB-D point-goal navigation
repo_name: navcmpo
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - search.suggest
    - search.highlight
    - content.code.copy
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            show_source: false
            docstring_style: google
            show_root_heading: true
            heading_level: 3
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true
exclude_docs: |
  gen_reference.py
not_in_nav: |
  /images/**
nav:
  - Home: index.md
  - Tutorials:
      - The quickstart: tutorials/quickstart.md
      - A policy for your building: tutorials/your-building.md
      - Serve it to your robot: tutorials/serve.md
      - Reproduce the paper's tables: tutorials/reproduce.md
  - How-to guides:
      - Build and ingest data: how-to/data.md
      - Train (Stage 1, Stage 2, seeds): how-to/training.md
      - Evaluate and compare: how-to/evaluation.md
      - Run on the robot's computer (ONNX): how-to/export.md
      - Serving in depth: how-to/serving.md
      - Use a GPU: how-to/gpu.md
      - Run on a Ray cluster: how-to/cluster.md
      - Watch episodes (Rerun): how-to/viewing.md
      - Troubleshooting: how-to/troubleshooting.md
  - Reference:
      - Command line: reference/cli.md
      - Configuration: reference/config.md
      - Artifacts: reference/artifacts.md
      - Python API: reference/python.md
  - Explanation:
      - The method: explanation/method.md
      - The design: explanation/design.md
  - Results: results.md
  - Changelog: changelog.md
