site_name: safe_metarl
site_description: Meta-RL of input-constrained control barrier functions on TorchRL
repo_url: ""
theme:
  name: material
  features: [navigation.sections, content.code.copy]
  font: false  # system fonts: the site loads nothing from the network
markdown_extensions:
  - admonition
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
  # docs/table3.md includes the report's generated tables (results/report/)
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
  - toc:
      permalink: true
# KaTeX is copied from its npm package into docs/assets/vendor by `make docs` (not committed):
# the maths renders offline and from file://.
extra_javascript:
  - assets/vendor/katex/katex.min.js
  - assets/javascripts/katex-init.js
extra:
  # the offline plugin would load this worker shim from a CDN; ours is copied from npm
  polyfills: [assets/vendor/iframe-worker/shim.js]
extra_css:
  - assets/vendor/katex/katex.min.css
  - assets/stylesheets/extra.css
plugins:
  - search
  - offline  # search and links work when the site is opened from disk
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: google
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            members_order: source
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - Architecture: architecture.md
  - The paper's filter: filter.md
  - The robust margin: robust.md
  - Using it from TorchRL: using-torchrl.md
  - Onboard (the exported controller): onboard.md
  - Scenarios:
      - Cruise control: scenarios/cruise.md
      - Docking: scenarios/docking.md
      - Inspection: scenarios/inspection.md
      - Adversarial variants: scenarios/adversarial.md
  - Algorithms:
      - Recurrent PPO: algorithms/ppo.md
      - Recurrent SAC: algorithms/sac.md
  - Backbones: backbones.md
  - Evaluation: evaluation.md
  - Reproducing the paper: reproduce.md
  - Results (the CPU study): results.md
  - Table 3, generated: table3.md
  - Sweeps and checkpoints: sweeps.md
  - Benchmarks: benchmarks.md
  - API:
      - Tensordict keys: api/keys.md
      - Maths: api/maths.md
      - Systems: api/systems.md
      - Safety: api/safety.md
      - Environments and filter: api/envs.md
      - Modules: api/modules.md
      - Onboard export: api/onboard.md
      - Evaluation and report: api/report.md
      - Experiment system: api/experiments.md
