"""The mapper's Adam (gassidy_core/slam/adam.py) against torch.optim.Adam, and that a SLAM
run no longer pays torch.optim's first-use import of torch._dynamo (2 s per run)."""
from __future__ import annotations

import subprocess
import sys

import torch

from gassidy_core.slam.adam import TensorAdam


def test_tensor_adam_is_torch_adam_bit_for_bit_with_groups_missing_grads_and_frozen_rows():
    gen = torch.Generator().manual_seed(3)
    shapes, rates = [(50, 3), (50, 4), (50,)], [1e-4, 2.5e-3, 0.05]
    ours = [torch.randn(s, generator=gen) for s in shapes]
    ref = [t.clone() for t in ours]
    initial = [t.clone() for t in ours]
    mine = TensorAdam(list(zip(ours, rates)))
    theirs = torch.optim.Adam([{"params": [t], "lr": r} for t, r in zip(ref, rates)])
    frozen = torch.arange(50) % 7 == 0
    for step in range(25):
        mine.zero_grad()
        theirs.zero_grad(set_to_none=True)
        for k, (a, b) in enumerate(zip(ours, ref)):
            if k == 2 and step % 4 == 1:
                continue   # no gradient this step: untouched, its step count stays
            g = torch.randn(a.shape, generator=gen) * [1e-6, 1.0, 40.0][step % 3]
            g[frozen] = 0.0
            a.grad, b.grad = g.clone(), g.clone()
        mine.step()
        theirs.step()
    for a, b in zip(ours, ref):
        assert torch.equal(a, b)
    assert not torch.equal(ours[0][~frozen], initial[0][~frozen])


def test_a_slam_run_does_not_import_torch_dynamo():
    """torch.optim.Adam's constructor imports torch._dynamo on first use (2.1 s on the
    2-core machine), which the first frame's mapping paid in every run and in the viewer."""
    code = (
        "import sys\n"
        "sys.path.insert(0, 'tests')\n"
        "from fast_settings import FAST, W, H\n"
        "from gassidy_core.config import load_config\n"
        "from gassidy_core.data.synthetic import generate_sequence\n"
        "from gassidy_core.slam.system import SlamSystem\n"
        "frames = generate_sequence('walking', n_frames=4, width=W, height=H, seed=0).frames\n"
        "s = SlamSystem(load_config('synthetic', FAST + ['keyframes.max_gap=2']), frames[0].intrinsics)\n"
        "for f in frames:\n"
        "    s.process(f, f.extras['instances'])\n"
        "s.finish()\n"
        "assert s.n_keyframes >= 2, s.n_keyframes\n"
        "print('dynamo' if 'torch._dynamo' in sys.modules else 'clean')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "clean"
