site_name: litevggt
site_description: A fast, checkpoint-compatible VGGT with geometry-aware cached token merging (LiteVGGT)
repo_name: litevggt
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Command line: command-line.md
  - Use the result: results.md
  - Performance: performance.md
  - Comparing the methods: comparison.md
  - Low memory: low-memory.md
  - Several GPUs: multi-gpu.md
  - Fine-tuning: fine-tuning.md
  - FP8: fp8.md
  - Evaluation: evaluation.md
  - The micro model: micro-model.md
  - How the code is laid out: architecture.md
  - API reference: api.md
hooks:
  - docs/hooks/benchmark_plots.py  # the benchmark plots on the site, from benchmarks/ (no second copy)
extra_css:
  - stylesheets/extra.css
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            heading_level: 2
            members_order: source
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
not_in_nav: |
  micro-rotations.md
exclude_docs: |
  hooks/
