#!/usr/bin/env python3
"""sinabs's cost per 1 ms ball frame, for the side-by-side figure of issue 15.

The shipped DynapCNN ball detector's architecture (models/ball-dynapcnn-trained.toml:
conv 4ch 5x5 s2 -> IAF -> avgpool 2 -> conv 4ch 3x3 -> IAF -> avgpool 2 -> dense 64 -> IAF
-> dense 128 -> IAF; multi-spike IAF, threshold 1, subtract reset, min_v -1), with the
trained weights read from the `.npz` when numpy can find them, one sparse 64x64 binary
frame per forward (one time step, batch 1), on ONE CPU thread as neurochip's bench runs.
sinabs computes every layer densely, so its cost does not depend on activity.

Set-up (a venv outside the repository): `python3 -m venv V && V/bin/pip install
sinabs==3.1.3`, then `V/bin/python scripts/sinabs_frame_bench.py [frames]` (random
sparse frames of the bench frame's 108 active pixels), or
`V/bin/python scripts/sinabs_frame_bench.py --frames FILE.npy` to run the frames neurochip
runs: `NEUROCHIP_DUMP_RALLY_FRAMES=DIR cargo bench --bench run -- run_speck2f_ball/frames_only`
writes the rally frames of `benches/run.rs` (`run --frames 200` from traces/rally.raw) to
DIR/run_speck2f_ball.npy (uint8, N x 64 x 64). Each round runs them in order as one stream
(states carried from frame to frame, as `run` carries them), reset between rounds.
Prints the median and the minimum of the per-frame wall time over rounds.
"""
import statistics
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import sinabs.layers as sl

torch.set_num_threads(1)
npy = None
if len(sys.argv) > 2 and sys.argv[1] == "--frames":
    npy = np.load(sys.argv[2])
    assert npy.ndim == 3 and npy.shape[1:] == (64, 64), f"{sys.argv[2]}: not N x 64 x 64"
    frames = npy.shape[0]
else:
    frames = int(sys.argv[1]) if len(sys.argv) > 1 else 2000


def iaf():
    # IAFSqueeze takes (batch x time, C, H, W), as sinabs's DynapCNN examples use it.
    return sl.IAFSqueeze(batch_size=1, spike_threshold=1.0, min_v_mem=-1.0)


net = nn.Sequential(
    nn.Conv2d(1, 4, 5, stride=2, bias=False), iaf(), nn.AvgPool2d(2),
    nn.Conv2d(4, 4, 3, bias=False), iaf(), nn.AvgPool2d(2),
    nn.Flatten(), nn.Linear(144, 64, bias=False), iaf(),
    nn.Linear(64, 128, bias=False), iaf(),
)
try:
    w = np.load("models/ball-dynapcnn-trained.npz")
    convs = [m for m in net if isinstance(m, (nn.Conv2d, nn.Linear))]
    for m, name in zip(convs, ["conv1", "conv2", "fc1", "fc2"]):
        key = next(k for k in w.files if k.startswith(name) and "weight" in k)
        m.weight.data = torch.tensor(w[key], dtype=torch.float32).reshape(m.weight.shape)
    print("trained weights from models/ball-dynapcnn-trained.npz")
except Exception as e:  # the timing does not depend on the weights: sinabs is dense
    print(f"random weights ({e})")

rng = np.random.default_rng(1)
x = torch.zeros((frames, 1, 1, 64, 64))
if npy is not None:
    x[:, 0, 0] = torch.tensor(npy.astype(np.float32))
    print(f"{frames} frames from {sys.argv[2]}, {int(npy.astype(bool).sum())} active pixels")
else:
    for t in range(frames):
        idx = rng.choice(64 * 64, 108, replace=False)  # the bench frame's 108 active pixels
        x[t, 0, 0].view(-1)[idx] = 1.0

with torch.no_grad():
    for t in range(50):  # warm-up
        net(x[t % frames])
    rounds = []
    for r in range(5):
        for m in net:
            if hasattr(m, "reset_states"):
                m.reset_states()
        t0 = time.perf_counter()
        for t in range(frames):
            net(x[t])
        rounds.append((time.perf_counter() - t0) / frames)
print(f"sinabs {__import__('sinabs').__version__}, torch {torch.__version__}, 1 thread: "
      f"{statistics.median(rounds) * 1e6:.1f} us per frame median of 5 rounds "
      f"(min {min(rounds) * 1e6:.1f} us), {frames} frames a round")
