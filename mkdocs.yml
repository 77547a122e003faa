# The docs site: `.venv/bin/mkdocs serve` (or `build --strict`, as tests/test_docs.py runs it).
# Offline: no web fonts (theme.font: false), no CDN, no math renderer (formulas are Unicode text).
site_name: coopload
site_description: Optimisation-based load distribution for cooperative manipulation
docs_dir: docs
site_dir: site
strict: true
not_in_nav: |
  sim/paper/video/README.md
exclude_docs: |
  _hooks.py
  *.pdf
  sim/*/results.csv
hooks:
  - docs/_hooks.py
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
theme:
  name: material
  font: false
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight:
      use_pygments: true
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: true
            separate_signature: true
nav:
  - Home: index.md
  - The math: math.md
  - Requests and responses: requests.md
  - Objects and placement: objects.md
  - Solvers: solvers.md
  - Robots: robots.md
  - Contact grasps: contacts.md
  - Streaming sessions: sessions.md
  - ROS 2, records and replay: ros2.md
  - A loop that holds its deadline: deadline.md
  - Ticks from the robot's state: robot-state.md
  - Capacity: capacity.md
  - Sweeps: sweeps.md
  - Simulation:
      - Validation in MuJoCo: simulation.md
      - The compiled controller: sim/controller-kernel.md
  - HTTP service: service.md
  - The robot registry: registry.md
  - Deployment: deploy.md
  - Benchmarks: benchmarks.md
  - Python API:
      - Guide: allocator-api.md
      - Reference:
          - coopload.core: reference/core.md
          - coopload.robots: reference/robots.md
          - coopload.capacity: reference/capacity.md
          - coopload.streaming: reference/streaming.md
          - coopload.service: reference/service.md
          - coopload.client: reference/client.md
          - coopload.settings: reference/settings.md
  - Project:
      - Layout: layout.md
      - Mutation testing: mutation.md
      - Contributing to the docs: contributing.md
