# Documentation site: python3 -m pip install -r docs/requirements.txt && mkdocs serve
# CI builds it with mkdocs build --strict into a temporary directory (see .ci/run).
site_name: tesseract-mb
site_description: Model-based multi-agent RL with low-rank CP tensors (model-based Tesseract, Mahajan et al., ICML 2021)
docs_dir: docs
strict: true

# Build inputs that are not pages (the generator of cli.md, the doc requirements).
exclude_docs: |
  gen_cli.py
  update_command_pages.py
  requirements.txt

theme:
  name: material
  font: false           # no web fonts fetched from a CDN: the site works offline
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: Light mode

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
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            docstring_options:
              # A few docstrings say "Other parameters are those of ..." inside Parameters, which
              # the numpy parser reads as a parameter named "Other"; do not fail the build on it.
              warn_unknown_params: false
              warn_missing_types: false
            docstring_section_style: table
            show_root_heading: false
            show_root_toc_entry: false
            show_source: false
            show_submodules: false
            members_order: source
            heading_level: 2
            filters: ["!^_"]
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: true
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            merge_init_into_class: true

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tutorial: tutorial.md
  - Architecture: architecture.md
  - Your own data: own-data.md
  - Large datasets: large-datasets.md
  - Your own environment: own-env.md
  - Command line: cli.md
  - Estimators: estimators.md
  - Planning: planning.md
  - Theory checks: theory.md
  - Figures: figures.md
  - Paper results:
      - results/index.md
      - Theorem 1: results/theorem1.md
      - Corollary 1.1: results/corollary1.md
      - Theorem 2: results/theorem2.md
      - Lemma 1: results/lemma1.md
      - Theorem 3: results/theorem3.md
      - Algorithm 1: results/algorithm1.md
  - API reference:
      - api/index.md
      - tesseract_mb.cp: api/cp.md
      - tesseract_mb.sparse: api/sparse.md
      - tesseract_mb.protocols: api/protocols.md
      - tesseract_mb.mmdp: api/mmdp.md
      - tesseract_mb.dense: api/dense.md
      - tesseract_mb.policies: api/policies.md
      - tesseract_mb.sampling: api/sampling.md
      - tesseract_mb.environment: api/environment.md
      - tesseract_mb.envs: api/envs.md
      - tesseract_mb.logs: api/logs.md
      - tesseract_mb.chunks: api/chunks.md
      - tesseract_mb.estimators:
          - api/estimators.md
          - observations: api/estimators-observations.md
          - streaming: api/estimators-streaming.md
          - stored: api/estimators-stored.md
          - tabular: api/estimators-tabular.md
          - als: api/estimators-als.md
          - lm: api/estimators-lm.md
          - robust: api/estimators-robust.md
          - ranks: api/estimators-ranks.md
          - joint: api/estimators-joint.md
          - distributions: api/estimators-distributions.md
          - rtpm: api/estimators-rtpm.md
          - mom: api/estimators-mom.md
          - convex: api/estimators-convex.md
          - model: api/estimators-model.md
          - errors: api/estimators-errors.md
          - registry: api/estimators-registry.md
          - heldout: api/estimators-heldout.md
          - judge: api/estimators-judge.md
          - files: api/estimators-files.md
      - tesseract_mb.planning: api/planning.md
      - tesseract_mb.algorithm: api/algorithm.md
      - tesseract_mb.baselines: api/baselines.md
      - tesseract_mb.theory: api/theory.md
      - tesseract_mb.scaling: api/scaling.md
      - tesseract_mb.checks: api/checks.md
      - tesseract_mb.sweep: api/sweep.md
      - tesseract_mb.experiments: api/experiments.md
      - tesseract_mb.cli: api/cli.md
      - tesseract_mb.exceptions: api/exceptions.md
