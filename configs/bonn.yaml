# BONN RGB-D Dynamic: denser depth, so the first map is seeded more sparsely (docs/design.md §3).
inherit_from: base.yaml

mapping:
  downsample_first: 64

# Processed at 320x240 like TUM (configs/tum.yaml says why); 0 = native 640x480.
data:
  width: 320
  height: 240
