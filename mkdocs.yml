site_name: fatjax
site_description: Simulate, stress-test and tune the FAT adaptive controller for nonholonomic robots, in JAX.
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
plugins:
  - search
  - gen-files:
      scripts:
        - docs/gen_pages.py
  - mkdocs-jupyter:
      execute: false
      include_source: true
      # A notebook's prose cells render their sentence from the values above: show the sentence.
      remove_tag_config:
        remove_input_tags: [prose]
  - mkdocstrings:
      handlers:
        python:
          options:
            show_root_heading: true
            show_source: false
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            merge_init_into_class: true
            filters: ["!^_"]
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
exclude_docs: |
  gen_pages.py
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - Your own plant in 20 lines: guides/own-plant.md
      - Simulating from Python: guides/python.md
      - Does every state converge?: guides/paper.md
      - How often does it converge?: guides/montecarlo.md
      - Process noise: guides/noise.md
      - Many machines: guides/many-machines.md
      - Where does it do worst?: guides/worst-case.md
      - How rare is a failure?: guides/rare-events.md
      - Tuning: guides/tuning.md
      - Why FAT stalls: guides/stall.md
      - Other plants and controllers: guides/plants-and-baselines.md
      - Extending fatjax: guides/extending.md
      - Defaults, and when to change them: guides/defaults.md
      - The command line: guides/command-line.md
  - Examples:
      - Reproducing the paper: notebooks/01_reproducing_the_paper.ipynb
      - Monte-Carlo: notebooks/02_montecarlo.ipynb
      - Tuning: notebooks/03_tuning.ipynb
      - Your own plant: notebooks/04_your_own_plant.ipynb
      - Interactive: notebooks/05_interactive.ipynb
      - Why FAT stalls: notebooks/06_why_fat_stalls.ipynb
  - Reference:
      - Simulation: api/simulation.md
      - Plants: api/plants.md
      - Controllers: api/controllers.md
      - Disturbances and samplers: api/disturbances-and-samplers.md
      - Studies: api/studies.md
      - Analysis: api/analysis.md
      - Devices: api/devices.md
      - The paper's setups: api/paper.md
      - More plants and setups: api/zoo.md
      - Costs and objectives: api/loss.md
      - Tuning: api/tune.md
      - Statistics: api/statistics.md
      - Export: api/export.md
      - Figures: api/plot.md
      - Command line: cli.md
  - Benchmarks: benchmarks.md
  - FAQ: faq.md
