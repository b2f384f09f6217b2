site_name: metarelabel
site_description: Meta-reinforcement learning with experience relabeling (PEARL, HTR), extensible with your own task families and strategies.
docs_dir: docs
site_dir: site
strict: true
not_in_nav: |
  results/*/**/*.md
  results/*/*.md
# The theme is mkdocs-material when installed (the docs extra), else MkDocs' own: `metarelabel-docs` picks it.
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Getting started: index.md
  - Methods:
      - PEARL: pearl.md
      - HTR (hindsight task relabeling): htr.md
      - DRaT (doubly robust augmented transfer), IST: drat.md
      - AIR (approximate-IRL relabeling): air.md
      - MIER (model identification and experience relabeling): mier.md
      - "Baselines: HFR, random relabeling, HIPI, MQL": baselines.md
  - Task families: envs.md
  - Bring your own family and strategy: extending.md
  - Python API:
      - Overview: api/index.md
      - Training and runs: api/run.md
      - Extension points and plugins: api/extend.md
      - Task families: api/envs.md
      - Strategies and agents: api/strategies.md
      - Configuration: api/config.md
      - Experiments and statistics: api/experiments.md
  - Sweeps and reports: sweeps.md
  - Several seeds in one process: seeds.md
  - Performance: performance.md
  - Reliability: reliability.md
  - Testing (oracle tests, the mutant guard, mutation testing): testing.md
  - Libraries we use and do not use: libraries.md
  - Results:
      - "Evidence: HTR on the point robot, 5 seeds": results/evidence-htr-point-robot.md
      - "Evidence: the oracle's budget probe": results/evidence-htr-oracle-budget.md
      - "Evidence: DRaT against PEARL on Hopper-Params": results/evidence-drat-hopper.md
      - HTR on the point robot: results/htr-point-robot.md
      - HTR on the MuJoCo goal families: results/htr-mujoco.md
      - PEARL on HalfCheetah-Vel: results/cheetah-vel-pearl.md
      - DRaT at a reduced budget: results/drat.md
      - DRaT on the sparse reacher (0.35 m): results/drat-reacher.md
      - MIER at a reduced budget: results/mier.md
      - Baselines at a reduced budget: results/baselines.md
      - Seeds batched and separate: results/seed-batch.md
      - The compiled step learns like the plain one: results/compile-check.md
  - Changelog: changelog.md
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            # "obs, next_obs: ..." documents two parameters at once; their types are in the signatures
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            members_order: source
            merge_init_into_class: true
            show_signature_annotations: true
            separate_signature: true
            filters: ["!^_"]
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: info
