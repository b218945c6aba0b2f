site_name: OCDrive
site_description: A testbed for object-centric driving policies on highway-env
docs_dir: docs
site_dir: site
nav:
  - Home: index.md
  - Environments: environments.md
  - Data: data.md
  - Training: training.md
  - ONNX: onnx.md
  - Evaluation: evaluation.md
  - DAgger: dagger.md
  - Learned detector: perception.md
  - Pretrained backbone: pretraining.md
  - On-policy data: on-policy.md
  - The study: study.md
  - Results: results.md
  - Findings: findings.md
  - Scale-out: scale-out.md
  - Speed: speed.md
  - Commands: commands.md
  - Reliability: reliability.md
  - Architecture: architecture.md
validation:
  # the results' figures and reports live in experiments/results/, outside docs/: links there
  # are kept as they are (they work on GitHub), not checked
  links:
    not_found: info
    unrecognized_links: info
    anchors: warn
