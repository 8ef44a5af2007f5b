site_name: torch_msql
site_description: Model-free optimal output-feedback tracking control by multistep Q-learning, in PyTorch
docs_dir: docs
site_dir: site
strict: true
theme:
  name: mkdocs
nav:
  - Home: index.md
  - User guide:
      - The method: guide/method.md
      - Runs, configs and TensorBoard: guide/runs.md
      - The servo formulation: guide/servo.md
      - The paper reproduced: guide/reproduce.md
      - Bring your own plant: guide/own-plant.md
      - Learn from a recorded log: guide/recorded-log.md
      - The alternatives: guide/alternatives.md
      - Reliability: guide/reliability.md
      - Batching, performance and sweeps: guide/performance.md
      - Python API and python-control: guide/python-api.md
      - Layout and development: guide/development.md
  - Reference:
      - Config reference: reference/config.md
      - API reference: reference/api.md
  - Results:
      - Report: report.md
      - Comparison: comparison.md
      - Noise study: noise.md
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
markdown_extensions:
  - tables
  - toc:
      permalink: true
