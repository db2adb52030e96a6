site_name: trfp
site_description: One-step flow policies for reinforcement learning (TRFP), trained with PyTorch, served with ONNX Runtime
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

# A page missing from the nav, a broken link or a broken anchor fails the strict build.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Training:
      - Training runs: training.md
      - Checkpoints and resume: checkpoints.md
      - Custom environments: custom-environments.md
      - Sweeps: sweeps.md
      - The method: method.md
  - Serving:
      - Model folders: model-format.md
      - The policy service: serving.md
      - Deployment: deployment.md
      - Faults, retries and drain: faults.md
      - Security: security.md
      - Observability: observability.md
      - Clients: clients.md
  - Results:
      - Overview: results/index.md
      - InvertedPendulum-v5: results/inverted-pendulum.md
      - MultiGoal-v0: results/multigoal.md
      - Hopper-v5: results/hopper.md
      - Walker2d-v5: results/walker2d.md
      - Ablations: results/ablations.md
      - Decoupled prefix: results/decoupled-prefix.md
      - Entropy accounting: results/entropy-ablation.md
      - Entropy accounting, decided: results/entropy-decision.md
      - bf16 training: results/bf16.md
  - Benchmarks: benchmarks.md
