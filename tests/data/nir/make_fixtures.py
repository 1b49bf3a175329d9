"""Writes the small NIR fixtures in this folder. Not run by the tests.

Usage (outside the repository's build, needs the `nir` package):
    python3 -m venv /tmp/nirvenv && /tmp/nirvenv/bin/pip install nir numpy
    /tmp/nirvenv/bin/python tests/data/nir/make_fixtures.py tests/data/nir
"""

import sys
from pathlib import Path

import h5py
import nir
import numpy as np

OUT = Path(sys.argv[1] if len(sys.argv) > 1 else ".")
rng = np.random.default_rng(7)


def w(*shape):
    # Quantised to 1/32 steps (as chips store them): small and gzip-friendly.
    return (rng.integers(-16, 16, size=shape) / 32.0).astype(np.float32)


def if_node(shape, thr=1.0):
    return nir.IF(r=np.ones(shape), v_threshold=np.full(shape, thr))


def conv(weight, input_shape, stride=1, padding=0, dilation=1, groups=1, bias=None):
    if bias is None:
        bias = np.zeros(weight.shape[0], dtype=np.float32)
    return nir.Conv2d(
        input_shape=input_shape,
        weight=weight,
        stride=stride,
        padding=padding,
        dilation=dilation,
        groups=groups,
        bias=bias,
    )


_create_dataset = h5py.Group.create_dataset


def _small_contiguous(self, name, *args, **kwargs):
    # Every gzip-chunked dataset costs about 2 KB of B-tree in the default (earliest)
    # HDF5 format: keep arrays under 256 elements contiguous so that the fixtures stay
    # small, and gzip the larger ones as nir.write does. Both layouts get tested.
    data = kwargs.get("data")
    if isinstance(data, np.ndarray) and data.size < 256 and "compression" in kwargs:
        kwargs.pop("compression")
        kwargs.pop("compression_opts", None)
    return _create_dataset(self, name, *args, **kwargs)


def write(name, nodes, edges, type_check=True, compression="gzip"):
    g = nir.NIRGraph(nodes=nodes, edges=edges, type_check=type_check)
    h5py.Group.create_dataset = _small_contiguous if compression == "mixed" else _create_dataset
    try:
        nir.write(OUT / name, g, compression="gzip" if compression == "mixed" else compression)
    finally:
        h5py.Group.create_dataset = _create_dataset


def ball():
    # The seed ball network (DynapCNN style): names chosen so that alphabetical
    # order differs from data-flow order.
    nodes = {
        "input": nir.Input(input_type=np.array([1, 64, 64])),
        "conv1": conv(w(4, 1, 5, 5), (64, 64), stride=2),
        "spk1": if_node((4, 30, 30)),
        "pool1": nir.SumPool2d(kernel_size=np.array([2, 2]), stride=np.array([2, 2]), padding=np.array([0, 0])),
        "conv2": conv(w(4, 4, 3, 3), (15, 15)),
        "spk2": if_node((4, 13, 13)),
        "pool2": nir.SumPool2d(kernel_size=np.array([2, 2]), stride=np.array([2, 2]), padding=np.array([0, 0])),
        "flat": nir.Flatten(input_type={"input": np.array([4, 6, 6])}, start_dim=0, end_dim=-1),
        "fc1": nir.Linear(weight=w(64, 144)),
        "spk3": if_node((64,)),
        "fc2": nir.Linear(weight=w(128, 64)),
        "spk4": if_node((128,), thr=2.0),
        "output": nir.Output(output_type=np.array([128])),
    }
    order = ["input", "conv1", "spk1", "pool1", "conv2", "spk2", "pool2", "flat",
             "fc1", "spk3", "fc2", "spk4", "output"]
    write("ball.nir", nodes, list(zip(order, order[1:])), compression="mixed")


def branch():
    # conv_a -> lif_a feeds two branches (conv_b -> cuba_b, conv_c -> if_c) that are
    # summed by an average pool; then flatten, affine, scale, and an IF that follows
    # no weight layer.
    n = 4 * 16 * 16
    nodes = {
        "input": nir.Input(input_type=np.array([2, 16, 16])),
        "conv_a": conv(w(4, 2, 3, 3), (16, 16), padding=1, bias=np.array([0.1, -0.2, 0.3, 0.0], dtype=np.float32)),
        "lif_a": nir.LIF(tau=np.full((4, 16, 16), 10.0), r=np.full((4, 16, 16), 10.0),
                         v_leak=np.zeros((4, 16, 16)), v_threshold=np.full((4, 16, 16), 1.0)),
        "conv_b": conv(w(4, 4, 3, 3), (16, 16), padding="same"),
        "cuba_b": nir.CubaLIF(tau_mem=np.full((4, 16, 16), 20.0), tau_syn=np.full((4, 16, 16), 5.0),
                              r=np.full((4, 16, 16), 20.0), v_leak=np.zeros((4, 16, 16)),
                              v_threshold=np.full((4, 16, 16), 1.0), w_in=np.full((4, 16, 16), 5.0)),
        "conv_c": conv(w(4, 4, 1, 1), (16, 16)),
        "if_c": if_node((4, 16, 16)),
        "pool": nir.AvgPool2d(kernel_size=np.array([2, 2]), stride=np.array([2, 2]), padding=np.array([0, 0])),
        "flat": nir.Flatten(input_type={"input": np.array([4, 8, 8])}, start_dim=0, end_dim=-1),
        "affine": nir.Affine(weight=w(10, n // 4), bias=w(10)),
        "scale": nir.Scale(scale=np.full(10, 0.5, dtype=np.float32)),
        "if_out": if_node((10,)),
        "output": nir.Output(output_type=np.array([10])),
    }
    edges = [
        ("input", "conv_a"), ("conv_a", "lif_a"),
        ("lif_a", "conv_b"), ("lif_a", "conv_c"),
        ("conv_b", "cuba_b"), ("conv_c", "if_c"),
        ("cuba_b", "pool"), ("if_c", "pool"),
        ("pool", "flat"), ("flat", "affine"), ("affine", "scale"),
        ("scale", "if_out"), ("if_out", "output"),
    ]
    write("branch.nir", nodes, edges, type_check=False, compression="mixed")


def nonsquare():
    c = conv(w(6, 3, 3, 5), (20, 17), stride=(2, 1), padding=(1, 2), dilation=(1, 2))
    # PyTorch rule per axis: floor((n + 2p - d(k-1) - 1) / s) + 1 -> (10, 13). NIR 1.0.8's
    # own Conv2d.output_type uses the kernel height for both axes and says (10, 17).
    out = [6, (20 + 2 - 1 * 2 - 1) // 2 + 1, (17 + 4 - 2 * 4 - 1) // 1 + 1]
    assert out == [6, 10, 13], out
    nodes = {
        "input": nir.Input(input_type=np.array([3, 20, 17])),
        "conv": c,
        "spk": if_node(tuple(int(x) for x in out)),
        "output": nir.Output(output_type=np.array(out)),
    }
    write("nonsquare.nir", nodes, [("input", "conv"), ("conv", "spk"), ("spk", "output")],
          type_check=False)


def mlp_nodes():
    return {
        "input": nir.Input(input_type=np.array([8])),
        "fc1": nir.Linear(weight=w(6, 8)),
        "spk1": if_node((6,)),
        "fc2": nir.Linear(weight=w(6, 6)),
        "spk2": if_node((6,)),
        "output": nir.Output(output_type=np.array([6])),
    }


def cycle():
    edges = [("input", "fc1"), ("fc1", "spk1"), ("spk1", "fc2"), ("fc2", "spk2"),
             ("spk2", "fc1"), ("spk2", "output")]
    write("cycle.nir", mlp_nodes(), edges, type_check=False)


def dangling():
    # nir.write checks nothing about edges, but be safe: rewrite the edges with h5py.
    edges = [("input", "fc1"), ("fc1", "spk1"), ("spk1", "fc2"), ("fc2", "spk2"),
             ("spk2", "output")]
    write("dangling.nir", mlp_nodes(), edges, type_check=False)
    with h5py.File(OUT / "dangling.nir", "r+") as f:
        del f["node/edges"]
        bad = edges + [("spk1", "ghost")]
        f["node"].create_dataset("edges", data=np.array(bad, dtype=object), dtype=h5py.string_dtype())


def unsupported():
    nodes = mlp_nodes()
    nodes["delay"] = nir.Delay(delay=np.ones(6))
    edges = [("input", "fc1"), ("fc1", "spk1"), ("spk1", "delay"), ("delay", "fc2"),
             ("fc2", "spk2"), ("spk2", "output")]
    write("unsupported.nir", nodes, edges, type_check=False)


def nan_weight():
    nodes = mlp_nodes()
    bad = w(6, 6)
    bad[2, 3] = np.nan
    nodes["fc2"] = nir.Linear(weight=bad)
    edges = [("input", "fc1"), ("fc1", "spk1"), ("spk1", "fc2"), ("fc2", "spk2"),
             ("spk2", "output")]
    write("nan_weight.nir", nodes, edges)


for make in [ball, branch, nonsquare, cycle, dangling, unsupported, nan_weight]:
    make()
for p in sorted(OUT.glob("*.nir")):
    print(p.name, p.stat().st_size)
