site_name: safe-nav
site_description: Gradient-based MPC and CBF safety filters for safe navigation, as Gymnasium environments and agents
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - pymdownx.superfences
  - pymdownx.snippets:
      check_paths: true
# docs/results is a link to results/: the figures, the tables and DECISIONS.md, one copy each.
exclude_docs: |
  results/records/
  results/**/records/
  results/**/*.jsonl
  results/**/*.csv
validation:
  omitted_files: info
  absolute_links: warn
  unrecognized_links: warn
  anchors: info
nav:
  - Home: index.md
  - Concepts and glossary: concepts.md
  - Using the environments: environments.md
  - The safety filter: filter.md
  - Bring your own env: bring-your-own-env.md
  - Planners and RL policies: planners.md
  - The harness: harness.md
  - Extending: extending.md
  - Results:
      - Table I: table-i.md
      - Robustness: robustness.md
      - Scaling study: scaling.md
      - Measurements and decisions: results/DECISIONS.md
  - Defaults and limitations: defaults.md
