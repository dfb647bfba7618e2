site_name: ftibvs-jax
site_description: A differentiable, batched JAX simulator of the fixed-time IBVS controller of Dai et al. (IEEE TCST 2024)
copyright: Copyright &copy; 2026 the ftibvs-jax authors (MIT)
docs_dir: docs
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow
nav:
  - Home: index.md
  - Tutorials:
      - Your own scenario: tutorial-own-scenario.md
      - Tuning the gains: tutorial-tuning.md
      - Monte-Carlo sweeps: tutorial-sweeps.md
  - User guide: guide.md
  - Results: results.md
  - Design: design.md
  - GPU: gpu.md
  - API reference: api.md
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
  - pymdownx.arithmatex:
      generic: true
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_submodules: false
            members_order: source
            filters: ["!^_"]
            heading_level: 2
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
