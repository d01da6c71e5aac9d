# The documentation site: `mkdocs serve`, `mkdocs build --strict -d site` (test/test_docs_site.py).
site_name: virtual_cavity
site_description: A virtual CW TESLA SRF cavity with LLRF and piezo-tuner control loops
docs_dir: docs
strict: true
theme:
  name: mkdocs
markdown_extensions:
  - tables
  - toc:
      permalink: true
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            members_order: source
nav:
  - Getting started:
      - index.md
      - Where things are: layout.md
  - Running (vcav run/report/replay/sweep/paper): running.md
  - Real-time mode: realtime.md
  - Distributed / ROS 2:
      - The nodes and their topics: nodes.md
      - Distributed engine: distributed.md
      - ros2 launch: launch.md
      - Interfaces: interfaces.md
  - Model: model.md
  - Parameters:
      - Configuration files: configuration.md
      - Every parameter (generated): parameters.md
  - Testing: testing.md
  - Reproduction: reproduction/reproduction.md
  - Studies:
      - Tuner controllers against the delay: tuner_study/tuner_study.md
      - Non-collocated piezo: noncollocated/noncollocated.md
      - Measurement chain: measurement/measurement.md
  - API reference:
      - virtual_cavity.model.cavity: api/cavity.md
      - virtual_cavity.sim.engine: api/engine.md
      - llrf_controller: api/llrf_controller.md
      - tuner_controller: api/tuner_controller.md
