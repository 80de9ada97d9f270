"""Built-in synthetic dynamic RGB-D scenes (a textured room, people walking, a moved box,
a hand-held Kinect-like camera) with exact poses, depth and instance masks.

Modules: textures (procedural materials), scene (primitives + ray casting), layout (room,
furniture, object models), motion (walkers, moved objects, camera paths), sensor (Kinect
depth/rgb model), sequence (variants + frame generator), writer (TUM-layout folder).
"""

from gassidy_core.data.synthetic.sequence import (
    GENERATOR_VERSION,
    TUM_FR3_INTRINSICS,
    VARIANTS,
    SyntheticFrame,
    SyntheticGenerator,
    SyntheticSequence,
    generate_sequence,
)
from gassidy_core.data.synthetic.writer import TumWriter, write_sequence

__all__ = [
    "GENERATOR_VERSION", "TUM_FR3_INTRINSICS", "VARIANTS", "SyntheticFrame", "SyntheticGenerator",
    "SyntheticSequence", "generate_sequence", "TumWriter", "write_sequence",
]
