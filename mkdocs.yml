site_name: jaxhydro
site_description: Hydraulically actuated robot arms and their robust controllers (PISMC, IJC) in JAX.
docs_dir: docs
strict: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    - scheme: default
      toggle:
        icon: material/weather-night
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/weather-sunny
        name: Light mode

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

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
              warn_missing_types: false
              returns_multiple_items: false
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            show_symbol_type_heading: true
            members_order: source
            separate_signature: true
            show_signature_annotations: false
            merge_init_into_class: true
            filters: ["!^_"]
            heading_level: 3

nav:
  - Getting started: index.md
  - Guides:
      - Your own robot (URDF, actuators, motion): guides/your-robot.md
      - Your own arm and controller: guides/custom-models.md
      - Monte Carlo: guides/monte-carlo.md
      - Tuning: guides/tuning.md
      - The real loop: guides/real-loop.md
      - Benchmarks and performance: performance.md
  - The model: model.md
  - API reference:
      - Plant, arm and actuators: api/plant.md
      - Controllers and switching: api/controllers.md
      - References: api/references.md
      - Rollout: api/rollout.md
      - The real loop: api/real-loop.md
      - Studies: api/studies.md
      - Design: api/design.md
      - Tuning: api/tuning.md
      - Utilities: api/utilities.md
