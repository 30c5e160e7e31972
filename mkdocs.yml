# The reference site: `tools/build-docs .venv` builds it into site/ (strict: any warning fails the build).
site_name: hhmm-fi
site_description: Probabilistic failure isolation for robots with parallel two-level HHMMs, in JAX
docs_dir: docs
site_dir: site
# Pages as page.html, not page/index.html: site/index.html then browses from the disk (file://).
use_directory_urls: false
strict: true

theme:
  name: material
  # System fonts: no request to a font service, so the site reads the same offline.
  font: false
  features:
    - navigation.sections
    - navigation.top
    - toc.follow
    - content.code.copy

nav:
  - Home: index.md
  - The method: method.md
  - File formats: formats.md
  - Benchmarks: benchmarks.md
  - The MJX fleet's faults: fleet.md
  - Real data (UCI): uci.md
  # notebooks/*.py (jupytext) mounted as tutorials/ by mkdocs-jupyter below.
  - Tutorials:
      - tutorials/quickstart.py
      - tutorials/paper_scenarios.py
      - tutorials/learning_cpts.py
  # One page per package, listing every public module found on disk (tools/mkdocs_hooks.py): a new module appears unedited.
  - API reference:
      - hhmm_jax: api/hhmm_jax.md
      - learning: api/learning.md
      - mjx_env: api/mjx_env.md
      - experiments: api/experiments.md

# README sections (index.md, formats.md), repository links, the role markup of the docstrings and the
# math of method.md: see the module's docstring.
hooks:
  - tools/mkdocs_hooks.py

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn

markdown_extensions:
  - toc:
      permalink: true
  - tables
  - admonition
  - attr_list
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite
  # $...$ and $$...$$ kept away from Markdown; the hooks turn them into MathML (no script, no network).
  - pymdownx.arithmatex:
      generic: true

plugins:
  - search
  # formats.md shows the format modules' docstrings that the API pages show too: a reference to one of
  # them goes to the nearer page.
  - autorefs:
      resolve_closest: true
  - mkdocs-jupyter:
      notebook_dirs:
        tutorials: notebooks
      include: ["*.py"]
      # Rendered from source without running them (a run takes minutes on a 2-core CPU); set
      # HHMM_DOCS_EXECUTE=true to run them and show their outputs.
      execute: !ENV [HHMM_DOCS_EXECUTE, false]
      allow_errors: false
      include_source: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            # Types live in signatures and in the shape-annotated prose, not in "Args:" entries.
            docstring_options:
              warn_missing_types: false
              warn_unknown_params: true
            # "a, b: text" entries split into one per name; reST "::" literal blocks fenced.
            extensions:
              - tools/griffe_docstrings.py:DocstringsAsMarkdown
            show_submodules: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_object_full_path: false
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            merge_init_into_class: true
            docstring_section_style: table
