# Overlay on params/plant.yaml: the plant without the Fig. 7 rule, the default until
# 2026-12-22. The figures of the docs measured before then are of this plant; add
# `--params params/plant.yaml --params params/overlays/fig7_rule_off.yaml` to reproduce one.
modes:
  flywheel_engage_min_j: 0.0
