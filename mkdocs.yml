# The documentation site: `make docs` builds it into site/ with --strict (a broken link, anchor
# or a page missing from the navigation fails the build); .ci/run builds it.
site_name: instrack
site_description: Regenerate, check and benchmark the InsTrack dataset from ScanNet++-layout scenes
docs_dir: docs
site_dir: site
use_directory_urls: false
strict: true

theme:
  name: material
  # no Google Fonts: the site must render offline (and the docs test opens it without a network)
  font: false
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - ScanNet++:
      - Reading ScanNet++ as downloaded: scannetpp.md
      - The release format: scannetpp-release.md
  - The pipeline:
      - Stages: pipeline.md
      - The paper's counts: paper-counts.md
      - Running, exit codes, faults: running.md
      - Outputs and formats: formats.md
  - Training:
      - Loading for training: loading.md
  - The benchmark:
      - Rules, floors, trackers: benchmark.md
      - The learned reference model: learned.md
  - Looking at it: looking.md
  - Scaling out: scaling.md
  - The same bytes on every machine: reproducibility.md
  - Performance: performance.md
  - Architecture: architecture.md
  - Contributing: contributing.md
  - API reference: api.md

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - attr_list
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_signature_annotations: true
            members_order: source
            merge_init_into_class: true
            show_if_no_docstring: false
            filters: ["!^_"]
