# The paper's literal reading of the decision (Wen et al., §III-C and §IV): each frame's
# loss flows -> GMM (one component when AIC_2 > 0) -> P(dynamic) > theta, and the lifecycle
# table (a new object is in use; once dynamic, out until 3 static frames in a row).
# Everything else is the base config; for a dataset's seeding densities add its keys, e.g.
# `--set mapping.downsample_first=64 --set mapping.downsample_keyframe=256` on BONN.
inherit_from: base.yaml

dynamics:
  filter: lifecycle
  evidence: flows
  aic_rule: paper_literal
