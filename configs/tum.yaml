# TUM RGB-D (fr1/fr2/fr3): the base defaults are the paper's TUM settings
# (down-sampling 32 / 128, depth scale 5000); intrinsics come from the dataset loader.
inherit_from: base.yaml
