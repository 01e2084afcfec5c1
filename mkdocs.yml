# The documentation site. Build: `mkdocs build --strict` (broken links, missing cross-references
# and docstring errors fail it). Generated pages: `python scripts/gen_docs.py`; measured tables:
# `python scripts/docs_tables.py all`. See docs/contributing-docs.md.
site_name: safemeta
site_description: Safe meta-reinforcement learning with anytime-safe dual-method policy adaptation
docs_dir: docs
site_dir: site
strict: true

theme:
  name: readthedocs
  highlightjs: false
  navigation_depth: 3

# Tables included into pages by pymdownx.snippets, not pages of their own.
exclude_docs: |
  results/

validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

markdown_extensions:
  - toc:
      permalink: true
  - admonition
  - tables
  - attr_list
  - md_in_html
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false
              warn_unknown_params: true
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            merge_init_into_class: true

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - Choosing coefficients: coefficients.md
  - Tutorials:
      - tutorials/index.md
      - Your own task family: tutorials/own-task-family.md
      - Several constraints: tutorials/several-constraints.md
      - Resuming a run: tutorials/resume.md
      - Running on a Ray cluster: tutorials/ray-cluster.md
      - Reproducing the paper's figures: tutorials/reproduce-figures.md
      - Comparing against baselines: tutorials/baselines.md
      - Deploying a meta-policy on your task: tutorials/deploy.md
  - Reference:
      - Command line: reference/cli.md
      - Configuration: reference/config.md
      - Python API:
          - reference/api/index.md
          - safemeta.tabular: reference/api/tabular.md
          - safemeta.tasks: reference/api/tasks.md
          - safemeta.rollouts: reference/api/rollouts.md
          - safemeta.policies: reference/api/policies.md
          - safemeta.adaptation: reference/api/adaptation.md
          - safemeta.meta: reference/api/meta.md
          - safemeta.experiments: reference/api/experiments.md
          - safemeta.deploy: reference/api/deploy.md
          - Utilities: reference/api/utilities.md
  - Navigation families: navigation.md
  - Limits and caveats: limits.md
  - Running on a Ray cluster (guide): ray.md
  - Design: design.md
  - The exact tabular core: tabular.md
  - Writing these docs: contributing-docs.md
