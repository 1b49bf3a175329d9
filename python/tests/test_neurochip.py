"""The Python package against the command line: the same JSON, the same traces, the same
errors. Run from anywhere: `pytest python/tests` (after `pip install ./python`)."""

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

import neurochip

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(os.environ.get("NEUROCHIP_BIN", ROOT / "target" / "release" / "neurochip"))
BALL = str(ROOT / "models" / "ball-dynapcnn.toml")
TRAINED = str(ROOT / "models" / "ball-dynapcnn-trained.toml")
LOIHI = str(ROOT / "models" / "ball-loihi2.toml")
RALLY = str(ROOT / "traces" / "rally.raw")


def cli(*args, code=0):
    if not BIN.exists():
        pytest.fail(f"{BIN} is missing: build it with `cargo build --release` (or set NEUROCHIP_BIN)")
    # From the same folder as this process, so that chip and model files resolve alike.
    r = subprocess.run([str(BIN), *args], capture_output=True, text=True)
    assert r.returncode == code, r.stderr
    return r


def cli_json(*args, code=0):
    # The package keeps every inference, as `run --per-inference` does (plain `run --json`
    # leaves `inferences` empty so that long runs stay flat in memory).
    extra = ["--per-inference"] if args and args[0] == "run" else []
    return json.loads(cli(*args, "--json", *extra, code=code).stdout)


def ball_frames(n):
    """`n` 64 x 64 binary frames of a ring moving right."""
    y, x = np.mgrid[0:64, 0:64]
    out = []
    for k in range(n):
        r = np.hypot(x - (20 + 3 * k), y - 32)
        out.append(((r > 9.8) & (r < 11.3)).astype(np.uint8))
    return np.stack(out)


def without(v, *keys):
    if isinstance(v, dict):
        return {k: without(x, *keys) for k, x in v.items() if k not in keys}
    if isinstance(v, list):
        return [without(x, *keys) for x in v]
    return v


def test_chips_are_the_clis():
    names = [c["name"] for c in neurochip.chips()]
    assert {"speck2f", "akd1000", "loihi2"} <= set(names)
    assert neurochip.chips() == cli_json("chips")


def test_map_is_the_clis_map_json():
    p = neurochip.map("speck2f", BALL)
    assert p["ok"] is True
    assert p == cli_json("map", "--chip", "speck2f", "--model", BALL)


def test_a_rejection_raises_mapping_rejected_with_the_violations():
    with pytest.raises(neurochip.MappingRejected) as e:
        neurochip.map("speck2f", LOIHI)
    assert any(v["constraint"] == "unsupported_neuron" for v in e.value.violations)
    assert e.value.placement == cli_json("map", "--chip", "speck2f", "--model", LOIHI, code=1)
    assert isinstance(e.value, neurochip.NeurochipError)
    assert neurochip.map("speck2f", LOIHI, check=False)["ok"] is False
    with pytest.raises(neurochip.MappingRejected):
        neurochip.run("speck2f", LOIHI, input=np.zeros((64, 64)))


def test_run_on_an_array_is_the_clis_run_on_the_same_npy(tmp_path):
    frames = ball_frames(3)
    f = tmp_path / "frames.npy"
    np.save(f, frames)
    sinabs = ({"steps": 2, "rule": "sinabs"}, ["--steps", "2", "--dynapcnn-rule", "sinabs"])
    for kw, args in [({}, []), sinabs]:
        got = neurochip.run("speck2f", TRAINED, input=frames, **kw)
        want = cli_json("run", "--model", TRAINED, "--input", str(f), *args)
        assert without(got, "input") == without(want, "input")
        assert len(got["inferences"]) == 3 and got["latency_us"] > 0
        # A path goes the same way as the array.
        by_path = neurochip.run("speck2f", TRAINED, input=f, **kw)
        assert without(by_path, "input") == without(want, "input")


def test_traces_are_numpy_arrays_equal_to_the_clis_json(tmp_path):
    frames = ball_frames(5)
    f = tmp_path / "moving.npy"
    np.save(f, frames)
    got = neurochip.run("speck2f", TRAINED, input=frames, input_steps=True, trace=True)
    want = cli_json("run", "--model", TRAINED, "--input", str(f), "--input-steps", "--trace")
    assert len(got["inferences"]) == 1 and got["steps"] == 5
    for g, w in zip(got["inferences"][0]["layers"], want["inferences"][0]["layers"]):
        for field, arr in g["trace"].items():
            assert isinstance(arr, np.ndarray)
            np.testing.assert_array_equal(arr, np.asarray(w["trace"][field]), err_msg=f"{g['name']} {field}")
        assert set(g["trace"]) == set(w["trace"])
        assert g["trace"]["spikes"].shape == (5, g["trace"]["v"].shape[1])
    assert without(got, "trace", "input") == without(want, "trace", "input")
    # Loihi: u too, and only the layers asked for.
    got = neurochip.run("loihi2", LOIHI, input=frames[:1], steps=3, trace_layers=["fc1"])
    layers = got["inferences"][0]["layers"]
    assert "trace" not in layers[0]
    assert layers[2]["trace"]["u"].shape == (3, 64)


def test_a_recording_and_its_ground_truth():
    got = neurochip.run("speck2f", TRAINED, frames=4)
    want = cli_json("run", "--frames", "4")
    assert without(got, "input") == without(want, "input")
    assert got["detection"]["frames"] + got["detection"]["silent_frames"] == 4


def test_errors_carry_the_clis_messages(tmp_path):
    with pytest.raises(neurochip.NeurochipError, match="nope.toml"):
        neurochip.map("speck2f", tmp_path / "nope.toml")
    msg = cli("map", "--chip", "speck2f", "--model", str(tmp_path / "nope.toml"), code=2).stderr
    with pytest.raises(neurochip.NeurochipError) as e:
        neurochip.map("speck2f", tmp_path / "nope.toml")
    assert str(e.value) in msg
    with pytest.raises(neurochip.NeurochipError, match="chip `nochip`"):
        neurochip.chips() and neurochip.map("nochip", BALL)
    with pytest.raises(neurochip.NeurochipError, match="32x32"):
        neurochip.run("speck2f", BALL, input=np.zeros((32, 32)))
    with pytest.raises(neurochip.NeurochipError, match="not a non-negative event count"):
        neurochip.run("speck2f", BALL, input=np.full((64, 64), np.nan))
    with pytest.raises(neurochip.NeurochipError, match="4 steps"):
        neurochip.run("speck2f", BALL, input=ball_frames(4), input_steps=True, steps=3)
    with pytest.raises(neurochip.NeurochipError, match="no hardware layer `conv9`"):
        neurochip.run("speck2f", BALL, input=ball_frames(1), trace_layers=["conv9"])
    with pytest.raises(neurochip.NeurochipError, match="rule"):
        neurochip.run("speck2f", BALL, input=ball_frames(1), rule="nope")


def test_trace_info_and_frames_are_the_clis(tmp_path):
    assert neurochip.trace_info(RALLY) == cli_json("trace", "info", RALLY)
    out = tmp_path / "f.npy"
    cli("trace", "frames", RALLY, "-o", str(out), "--max-frames", "30")
    want = np.load(out)
    got, rois = neurochip.frames(RALLY, max_frames=30, with_rois=True)
    assert got.dtype == np.uint8 and got.shape == want.shape == (30, 64, 64)
    np.testing.assert_array_equal(got, want)
    assert len(rois["x0"]) == 30
    with pytest.raises(neurochip.NeurochipError, match="follow"):
        neurochip.frames(RALLY, follow="nowhere")


def test_the_readme_example_with_a_nir_file_written_by_nir(tmp_path):
    nir = pytest.importorskip("nir")
    rng = np.random.default_rng(0)
    w = lambda *s: rng.integers(-8, 16, s) / 16.0  # noqa: E731
    graph = nir.NIRGraph(
        nodes={
            "input": nir.Input(input_type=np.array([1, 16, 16])),
            "conv": nir.Conv2d(input_shape=(16, 16), weight=w(4, 1, 3, 3), stride=2, padding=0,
                               dilation=1, groups=1, bias=np.zeros(4)),
            "spk1": nir.IF(r=np.ones((4, 7, 7)), v_threshold=np.ones((4, 7, 7))),
            "flat": nir.Flatten(input_type={"input": np.array([4, 7, 7])}, start_dim=0, end_dim=-1),
            "fc": nir.Affine(weight=w(10, 196), bias=np.zeros(10)),
            "spk2": nir.IF(r=np.ones(10), v_threshold=np.ones(10)),
            "output": nir.Output(output_type=np.array([10])),
        },
        edges=[("input", "conv"), ("conv", "spk1"), ("spk1", "flat"), ("flat", "fc"),
               ("fc", "spk2"), ("spk2", "output")],
    )
    path = tmp_path / "net.nir"
    nir.write(path, graph)
    assert neurochip.map("speck2f", path)["ok"]
    frame = rng.integers(0, 2, (16, 16))
    r = neurochip.run("speck2f", path, input=frame, steps=4, trace=True)
    assert r["latency_us"] > 0 and r["energy_uj"] > 0
    assert r["inferences"][0]["layers"][0]["trace"]["spikes"].shape == (4, 4 * 7 * 7)
    np.save(tmp_path / "frame.npy", frame)
    want = cli_json("run", "--chip", "speck2f", "--model", str(path), "--input",
                    str(tmp_path / "frame.npy"), "--steps", "4")
    assert without(r, "trace", "input") == without(want, "input")


def test_dt_reads_nir_time_constants_in_seconds_as_the_cli_does():
    model = str(ROOT / "tests" / "data" / "nir" / "lif_snntorch.nir")
    got = neurochip.map("loihi2", model, dt=1e-4)
    assert got == cli_json("map", "--chip", "loihi2", "--model", model, "--dt", "1e-4")
    assert got["dt_s"] == 1e-4
    # map only counts resources: without dt it loads the file as it is, as the CLI does,
    # naming the LIF nodes whose decays it left undetermined; run still needs dt.
    bare = neurochip.map("loihi2", model)
    assert bare == cli_json("map", "--chip", "loihi2", "--model", model)
    assert bare["lif_decays_undetermined"]
    assert bare["layers"] == got["layers"]
    with pytest.raises(neurochip.NeurochipError, match="--dt"):
        neurochip.run("loihi2", model, input=np.zeros((1, 4)))
    for bad in [0.0, -1e-3, float("nan")]:
        with pytest.raises(neurochip.NeurochipError, match="positive number of seconds"):
            neurochip.run("loihi2", model, input=np.zeros((1, 4)), dt=bad)
