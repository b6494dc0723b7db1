# The documentation site: `pip install -e ".[docs]"` then `mkdocs build --strict` (every warning is an
# error; docs/hooks.py writes the generated reference pages and runs every command block of the pages).
site_name: quadmpc
site_description: Exponentially parametrized MPC of a quadrotor, co-simulated against a C FMI plant FMU
repo_name: quadmpc
docs_dir: docs
site_dir: site
strict: true
use_directory_urls: false
exclude_docs: |
  hooks.py
  gen_reference.py
  bench.md
  __pycache__/
hooks:
  - docs/hooks.py
validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - navigation.indexes
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      primary: indigo

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - footnotes
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: [docs, .]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            heading_level: 2

nav:
  - Home: index.md
  - Tutorial: tutorial.md
  - How-to guides:
      - Run a parameter sweep: howto/sweeps.md
      - A sweep on a Dask cluster: howto/dask.md
      - The FMUs in other engines: howto/engines.md
      - Linearise and control another FMU: howto/other-fmu.md
      - Regression comparisons in CI: howto/regression.md
      - Reading the result files: howto/results.md
  - Reference:
      - Scenario files: reference/scenario.md
      - Sweep files: reference/sweep.md
      - The quadmpc command: reference/cli.md
      - Result files: reference/results.md
      - The plant FMU's variables: reference/fmu.md
      - Python API:
          - controller: reference/api/controller.md
          - cosim (co-simulation core): reference/api/cosim.md
          - cosim.sweep and cosim.export: reference/api/sweep-export.md
  - Explanations:
      - The paper's scenario: explanation/paper.md
      - Prediction and parametrization: explanation/prediction.md
      - The virtual input: explanation/virtual-input.md
      - Estimator and offset-free MPC: explanation/estimator.md
      - Terminal cost: explanation/terminal-cost.md
      - Angle margin for model error: explanation/margins.md
      - A full MPC that survives model error: explanation/robustness.md
      - Solvers and "auto": explanation/solvers.md
      - The controller FMU: explanation/controller-fmu.md
      - Trajectories: explanation/trajectories.md
      - The code's layout: explanation/layout.md
  - Benchmarks and reliability:
      - Benchmarks: benchmarks.md
      - Reliability: reliability.md
      - The test suite: reference/tests.md
  - About:
      - These docs: about.md
      - Contributing: contributing.md
