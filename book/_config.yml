# Jupyter Book 1 (Sphinx-based) configuration. Build with `make book` (see README).
title: "nerf-edu: volume rendering from first principles to head avatars"
author: the nerf-edu authors
copyright: "2026"
only_build_toc_files: true

# Chapters are executed (timed, failing on any error) by .ci/execute_notebooks.py, which writes
# the executed copies to book/chapters/; the book then renders those outputs as they are.
execute:
  execute_notebooks: "off"

parse:
  myst_enable_extensions:
    - amsmath
    - dollarmath
    - colon_fence
    - deflist

bibtex_bibfiles:
  - references.bib

html:
  use_issues_button: false
  use_repository_button: false
  use_edit_page_button: false
  use_download_button: false

launch_buttons:
  notebook_interface: classic
  binderhub_url: ""
  colab_url: ""
  thebe: false

sphinx:
  extra_extensions:
    - sphinx-mathjax-offline
  config:
    bibtex_reference_style: author_year
    # Numbered entries sorted by author and year (the default 'alpha' labels garble names).
    bibtex_default_style: plain
    # Everything is local: no fonts, scripts or themes are fetched at build or read time.
    html_theme_options:
      navigation_with_keys: false
      show_toc_level: 2
      home_page_in_toc: true
    nb_merge_streams: true
