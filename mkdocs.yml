site_name: convexmpc
site_description: Model predictive control posed as quadratic programs, and the quadruple-tank study
docs_dir: docs
site_dir: site
strict: true

exclude_docs: |
  _hooks/

hooks:
  - docs/_hooks/pages.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - navigation.footer
    - navigation.indexes
    - content.code.copy
    - search.suggest
    - toc.follow
  palette:
    - scheme: default
      primary: indigo
      accent: indigo

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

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
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite
  - pymdownx.arithmatex:
      generic: true

extra_javascript:
  - assets/katex/katex.min.js
  - assets/katex/contrib/auto-render.min.js
  - assets/katex.js
extra_css:
  - assets/katex/katex.min.css
  - assets/extra.css

plugins:
  - search
  - autorefs:
      resolve_closest: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            docstring_options:
              warn_unknown_params: true
            extensions:
              - docs/_hooks/griffe_rst.py:RstToMarkdown
            filters: public
            members_order: source
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            merge_init_into_class: true
            show_if_no_docstring: true
            docstring_section_style: table
            show_bases: true
            summary: false

nav:
  - Home: index.md
  - Getting started:
      - Install: getting-started/install.md
      - The first LMPC in 20 lines: getting-started/first-lmpc.md
      - The closed loop: getting-started/closed-loop.md
      - Reading a Solution: getting-started/solution.md
  - Concepts:
      - The optimal control problem: concepts/problem.md
      - The QP it becomes: concepts/qp.md
      - Warm starts: concepts/warm-starts.md
      - Soft constraints and the exact penalty: concepts/soft-constraints.md
      - The SQP and its Hessian: concepts/sqp.md
      - Offset-free MPC: concepts/offset-free.md
      - The terminal weight: concepts/terminal-weight.md
  - How-to guides:
      - Bring your own plant: how-to/own-plant.md
      - Outputs and targets: how-to/outputs-and-targets.md
      - Rate limits, polytopes, terminal sets: how-to/rates-polytopes-terminal.md
      - Previews and measured disturbances: how-to/previews-and-disturbances.md
      - Online changes and saving: how-to/online-changes-and-saving.md
      - Choose a QP backend: how-to/qp-backend.md
      - Tune the SQP (Hessian, scaling, budgets): how-to/sqp.md
      - Identify a network and control with it: how-to/network.md
      - Run a sweep on a Dask cluster: how-to/dask.md
      - Export and use an FMU: how-to/fmu.md
      - Speed tips: how-to/speed.md
      - Speed and size: how-to/speed-and-size.md
  - The quadruple-tank study:
      - The paper in a page: study/paper.md
      - Our Table 5 and figures: results/report.md
      - Table 5 on the rig: results/rig/report.md
      - The fine-scale plant: fine_plant.md
      - The mismatch dial: study/mismatch-dial.md
      - The comparison along the dial: mismatch.md
      - Offset-free on the rig: offset_free.md
      - Fault scenarios: faults.md
      - Reliability: reliability.md
      - Reproduce each result: study/reproduce.md
  - Notebooks:
      - notebooks/index.md
      - A linear MPC from the QP up: notebooks/01_linear_mpc_from_the_qp_up.md
      - LTV vs nonlinear on the tank: notebooks/02_ltv_vs_nonlinear.md
      - Identify a network, control with it: notebooks/03_identify_and_control.md
      - Offset-free on a mismatched plant: notebooks/04_offset_free.md
  - Examples:
      - examples/index.md
  - API reference:
      - convexmpc: reference/convexmpc.md
      - convexmpc.model: reference/convexmpc.model.md
      - convexmpc.control: reference/convexmpc.control.md
      - convexmpc.estimation: reference/convexmpc.estimation.md
      - convexmpc.targets: reference/convexmpc.targets.md
      - convexmpc.qp: reference/convexmpc.qp.md
      - convexmpc.sim: reference/convexmpc.sim.md
      - convexmpc.study: reference/convexmpc.study.md
      - plants: reference/plants.md
      - plants.fmu: reference/plants.fmu.md
      - nn: reference/nn.md
