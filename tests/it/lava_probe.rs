//! Per-step agreement with spikes, currents and voltages that Lava 0.10.0 itself produced
//! (`tests/data/lava/*.json`, see its README): the networks run through `neurochip run
//! --chip loihi2 --input-steps --trace --json` and every layer's spikes, u and v must equal
//! Lava's at every step. The expected values come from Lava runs, not from an integrator
//! written here, so a rule we got wrong in Lava's arithmetic or wiring (a weight encoding,
//! a delay, a layout) shows up as a mismatch.

use std::path::Path;

use serde_json::Value;

use crate::common::{neurochip, npy_f32, npy_u8, root, tempdir};

fn ints(v: &Value) -> Vec<i64> {
    v.as_array()
        .expect("an array")
        .iter()
        .map(|x| x.as_i64().expect("an integer"))
        .collect()
}

fn rows(v: &Value) -> Vec<Vec<i64>> {
    v.as_array().expect("rows").iter().map(ints).collect()
}

/// The case's model, weights and input in a fresh directory; returns the run's JSON.
fn run_case(name: &str) -> (Value, Value) {
    let path = root().join(format!("tests/data/lava/{name}.json"));
    let text = std::fs::read_to_string(&path).unwrap();
    let case: Value = serde_json::from_str(&text).unwrap();
    let dir = tempdir(&format!("lava-{name}"));
    std::fs::write(dir.join("model.toml"), case["model_toml"].as_str().unwrap()).unwrap();
    let wdir = dir.join("weights");
    std::fs::create_dir_all(&wdir).unwrap();
    for (k, w) in case["weights"].as_object().unwrap() {
        let shape: Vec<usize> = ints(&w["shape"]).iter().map(|&d| d as usize).collect();
        let data: Vec<f32> = ints(&w["data"]).iter().map(|&x| x as f32).collect();
        std::fs::write(wdir.join(format!("{k}.npy")), npy_f32(&shape, &data)).unwrap();
    }
    let shape: Vec<usize> = ints(&case["input"]["shape"])
        .iter()
        .map(|&d| d as usize)
        .collect();
    let mut x = vec![0u8; shape.iter().product()];
    for i in ints(&case["input"]["spikes"]) {
        x[i as usize] = 1;
    }
    std::fs::write(dir.join("input.npy"), npy_u8(&shape, &x)).unwrap();
    let arg = |f: &str| dir.join(f).to_string_lossy().into_owned();
    let (m, i) = (arg("model.toml"), arg("input.npy"));
    let r = neurochip(&[
        "run",
        "--chip",
        "loihi2",
        "--model",
        &m,
        "--input",
        &i,
        "--input-steps",
        "--trace",
        "--json",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let _ = std::fs::remove_dir_all(Path::new(&dir));
    (case, serde_json::from_str(&r.stdout).unwrap())
}

/// Every layer's spikes, u and v at every step equal Lava's; returns the spikes per layer.
fn assert_matches_lava(name: &str) -> (Value, Vec<usize>) {
    let (case, got) = run_case(name);
    let steps = case["steps"].as_u64().unwrap() as usize;
    let layers = got["inferences"][0]["layers"].as_array().unwrap();
    let want = case["layers"].as_array().unwrap();
    assert_eq!(layers.len(), want.len(), "{name}: hardware layers");
    let mut counts = Vec::new();
    for (l, (g, w)) in layers.iter().zip(want).enumerate() {
        let n = w["neurons"].as_u64().unwrap() as usize;
        let t = &g["trace"];
        let spikes = rows(&t["spikes"]);
        assert_eq!(spikes.len(), steps, "{name} layer {l}: steps");
        let mut lava = vec![vec![0i64; n]; steps];
        for e in rows(&w["spikes"]) {
            lava[e[0] as usize][e[1] as usize] = 1;
        }
        let (u, v) = (rows(&t["u"]), rows(&t["v"]));
        let (lu, lv) = (rows(&w["u"]), rows(&w["v"]));
        for s in 0..steps {
            assert_eq!(spikes[s], lava[s], "{name} layer {l} spikes, step {s}");
            assert_eq!(u[s], lu[s], "{name} layer {l} u, step {s}");
            assert_eq!(v[s], lv[s], "{name} layer {l} v, step {s}");
        }
        counts.push(lava.iter().flatten().filter(|&&k| k != 0).count());
    }
    (case, counts)
}

/// Two convolutions with stride and padding (a 3 x 2 kernel at stride 2 x 3 padded 1 on
/// both axes, then a grouped 2 x 3 one at stride 1 x 2 padded along x), odd 8-bit weights, per-channel biases, then a Dense over
/// the flattened map. Probed on Lava 0.10.0: its fixed-point Conv uses the kernel as given,
/// where Dense's mixed-sign 8-bit encoding drops each odd weight's last bit (our engine
/// encoded conv kernels as Dense until then, and disagreed from the first spike).
#[test]
fn lava_conv_stride_padding_odd_weights_per_step() {
    let (case, counts) = assert_matches_lava("conv_stride_pad_odd");
    // The case discriminates: every layer is active, and the first kernel is all odd.
    assert!(counts.iter().all(|&c| c > 10), "too quiet: {counts:?}");
    let w0 = ints(&case["weights"]["l0.weight"]["data"]);
    assert!(w0.iter().all(|&w| w % 2 != 0));
}

/// Dense at its limits, as Lava computes it: weights beyond 8 bits clipped by sign mode
/// (mixed, then excitatory) and odd ones truncated, a weight exponent of 4 whose inputs
/// wrap u at 24 bits, and a bias of `-4096 << 7`.
#[test]
fn lava_dense_limits_per_step() {
    let (case, counts) = assert_matches_lava("dense_limits");
    assert!(counts.iter().all(|&c| c > 5), "too quiet: {counts:?}");
    // u wrapped (Lava's once-only 24-bit wrap) at least once in the first layer.
    let u = rows(&case["layers"][0]["u"]);
    assert!(
        u.iter().flatten().any(|&x| x <= -(1 << 22)),
        "no wrap to test"
    );
    let w0 = ints(&case["weights"]["l0.weight"]["data"]);
    assert!(w0.iter().any(|&w| w > 255) && w0.iter().any(|&w| w % 2 != 0));
}

/// Dense with fewer weight bits in each sign mode: inhibitory at 4 bits (under a positive
/// bias), mixed at 5, excitatory at 3. Probed on Lava 0.10.0: an all-negative matrix is
/// truncated by its magnitudes (`-200` at 4 bits is `-192`), where the engine shifted the
/// negative values themselves (`-208`) until then.
#[test]
fn lava_dense_weight_bits_by_sign_mode_per_step() {
    let (case, counts) = assert_matches_lava("dense_low_bits");
    assert!(counts.iter().all(|&c| c > 5), "too quiet: {counts:?}");
    // Inhibitory weights whose magnitude the 4-bit truncation changes (not multiples of 16).
    let w0 = ints(&case["weights"]["l0.weight"]["data"]);
    assert!(w0.iter().all(|&w| w <= 0) && w0.iter().any(|&w| w % 16 != 0));
}
