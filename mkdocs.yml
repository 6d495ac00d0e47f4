site_name: evoac
site_description: Hybrid evolution strategies + policy gradients in JAX, many seeds as one compiled program
docs_dir: docs
strict: true
theme:
  name: material
  features: [navigation.sections, navigation.top, content.code.copy]
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]  # results files generated outside docs/ (benchmarks/*.md) are included
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: null  # prose docstrings: shown as written, no section parsing
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts:
      - The algorithm contract: concepts/architecture.md
      - Budgets and accounting: concepts/definitions.md
      - The run directory: concepts/run-directory.md
  - How-to:
      - Your own environment: how-to/own-env.md
      - Your own algorithm: how-to/own-algorithm.md
      - Gymnasium: how-to/gymnasium.md
      - Sweeps, tuning and Ray: how-to/sweeps.md
      - Brax and GPU: how-to/brax-gpu.md
  - The paper's reproduction: reproduction.md
  - Results:
      - Baselines (rl-zoo, SB3): results/baselines.md
      - The zoo: results/zoo.md
      - PPO and continuous actions: results/ppo.md
      - MountainCar: results/mountaincar.md
      - E-PPO: results/eppo.md
      - Throughput: results/throughput.md
  - API reference:
      - evoac (train, Run): reference/api.md
      - Algorithms: reference/algorithms.md
      - Environments: reference/envs.md
      - Runner: reference/runner.md
      - Experiments and the CLI: reference/experiments.md
      - Analysis: reference/analysis.md
