//! NIR import: fixtures written by the `nir` Python package (see `tests/data/nir/README.md`).

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

use neurochip::model::{
    load, load_nir, ModelError, Network, Neuron, Op, Padding, PoolKind, Reset, Shape,
};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/nir")
        .join(name)
}

fn ok(name: &str) -> Network {
    load_nir(&fixture(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// The error of loading `path`, which must be `ModelError::Nir` naming the file; never a panic.
fn nir_error(path: &Path) -> String {
    let result = catch_unwind(AssertUnwindSafe(|| load_nir(path)))
        .unwrap_or_else(|_| panic!("{}: load_nir panicked", path.display()));
    match result {
        Ok(_) => panic!("{}: expected an error", path.display()),
        Err(e @ ModelError::Nir { .. }) => {
            let text = e.to_string();
            assert!(
                text.contains(&path.display().to_string()),
                "error does not name the file: {text}"
            );
            text
        }
        Err(e) => panic!("{}: expected ModelError::Nir, got {e:?}", path.display()),
    }
}

fn names(net: &Network) -> Vec<&str> {
    net.layers.iter().map(|l| l.name.as_str()).collect()
}

fn if_neuron(threshold: f64) -> Neuron {
    Neuron::If {
        threshold,
        reset: Reset::Subtract,
        min_v: None,
        multi_spike: false,
    }
}

/// A scratch folder for this test process.
fn scratch(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("neurochip-nir-{}-{tag}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn ball_network_imports_in_data_flow_order() {
    let net = ok("ball.nir");
    assert_eq!(net.name, "ball");
    assert_eq!(net.input, Shape::new(1, 64, 64));
    assert_eq!(net.seed, None);
    // IF nodes fold into the layer before; names follow edges, not HDF5's name order.
    assert_eq!(
        names(&net),
        ["conv1", "pool1", "conv2", "pool2", "flat", "fc1", "fc2"]
    );
    let shapes: Vec<Shape> = net.layers.iter().map(|l| l.out_shape).collect();
    assert_eq!(
        shapes,
        [
            Shape::new(4, 30, 30),
            Shape::new(4, 15, 15),
            Shape::new(4, 13, 13),
            Shape::new(4, 6, 6),
            Shape::new(144, 1, 1),
            Shape::new(64, 1, 1),
            Shape::new(128, 1, 1),
        ]
    );
    for (i, l) in net.layers.iter().enumerate() {
        let want: Vec<usize> = if i == 0 { vec![] } else { vec![i - 1] };
        assert_eq!(l.inputs, want, "{}", l.name);
    }
    let neurons: Vec<&Neuron> = net.layers.iter().map(|l| &l.neuron).collect();
    let none = Neuron::None;
    assert_eq!(
        neurons,
        [
            &if_neuron(1.0),
            &none,
            &if_neuron(1.0),
            &none,
            &none,
            &if_neuron(1.0),
            &if_neuron(2.0)
        ]
    );
    let Op::Conv2d(c1) = &net.layers[0].op else {
        panic!("conv1 is not a conv")
    };
    assert_eq!(
        (c1.out_channels, c1.kernel, c1.stride, c1.padding, c1.bias),
        (4, [5, 5], [2, 2], Padding::Explicit([0, 0]), false)
    );
    let Op::Pool(p) = &net.layers[1].op else {
        panic!("pool1 is not a pool")
    };
    assert_eq!(
        (p.kind, p.kernel, p.stride),
        (PoolKind::Sum, [2, 2], [2, 2])
    );
    // All-zero conv biases are dropped; Linear has none.
    assert!(net.layers.iter().all(|l| l.bias.is_none()));
    let w: Vec<Vec<usize>> = net
        .layers
        .iter()
        .filter_map(|l| l.weight.as_ref().map(|t| t.shape.clone()))
        .collect();
    assert_eq!(
        w,
        [
            vec![4, 1, 5, 5],
            vec![4, 4, 3, 3],
            vec![64, 144],
            vec![128, 64]
        ]
    );
    // The generator quantises weights to 1/32 steps in [-0.5, 0.5).
    let fc1 = net.layers[5].weight.as_ref().unwrap();
    assert_eq!(fc1.data.len(), 64 * 144);
    assert!(fc1
        .data
        .iter()
        .all(|&v| (-0.5..0.5).contains(&v) && (v * 32.0).fract() == 0.0));
    assert!(fc1.data.iter().any(|&v| v != 0.0));
    assert_eq!(net.outputs(), vec![6]);
}

#[test]
fn load_dispatches_on_extension() {
    let net = load(&fixture("ball.nir")).unwrap();
    assert_eq!(net.layers.len(), 7);
    let dir = scratch("dispatch");
    let upper = dir.join("BALL.NIR");
    std::fs::copy(fixture("ball.nir"), &upper).unwrap();
    assert_eq!(load(&upper).unwrap().layers.len(), 7);
    // Anything else is read as TOML: a NIR file under another name is a TOML error.
    let other = dir.join("ball.toml");
    std::fs::copy(fixture("ball.nir"), &other).unwrap();
    assert!(matches!(load(&other), Err(ModelError::Config(_))));
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn branching_graph_keeps_both_branches() {
    let net = ok("branch.nir");
    assert_eq!(net.input, Shape::new(2, 16, 16));
    assert_eq!(
        names(&net),
        ["conv_a", "conv_b", "conv_c", "pool", "flat", "affine", "scale", "if_out"]
    );
    let idx = |n: &str| net.index_of(n).unwrap();
    assert_eq!(
        net.consumers(idx("conv_a")),
        vec![idx("conv_b"), idx("conv_c")]
    );
    assert_eq!(
        net.layers[idx("pool")].inputs,
        vec![idx("conv_b"), idx("conv_c")]
    );
    assert_eq!(net.layers[idx("pool")].out_shape, Shape::new(4, 8, 8));
    assert_eq!(net.outputs(), vec![idx("if_out")]);
    // A non-zero bias is kept (conv and affine).
    assert_eq!(
        net.layers[idx("conv_a")].bias,
        Some(vec![0.1, -0.2, 0.3, 0.0])
    );
    assert!(matches!(&net.layers[idx("conv_a")].op, Op::Conv2d(c) if c.bias));
    assert_eq!(
        net.layers[idx("affine")].bias.as_ref().map(Vec::len),
        Some(10)
    );
    assert!(
        matches!(&net.layers[idx("affine")].op, Op::Linear(l) if l.bias && l.out_features == 10)
    );
    // padding = "same" keeps 16x16.
    let Op::Conv2d(b) = &net.layers[idx("conv_b")].op else {
        panic!()
    };
    assert_eq!(b.padding, Padding::Same);
    assert_eq!(net.layers[idx("conv_b")].out_shape, Shape::new(4, 16, 16));
    // LIF (tau = r = 10): gain 1; CubaLIF (tau_mem = r = 20, tau_syn = w_in = 5): gain 1.
    assert_eq!(
        net.layers[idx("conv_a")].neuron,
        Neuron::Lif {
            du: 4095,
            dv: 410,
            vth: 256,
            bias_mant: 0,
            bias_exp: 0
        }
    );
    assert_eq!(
        net.layers[idx("conv_b")].neuron,
        Neuron::Lif {
            du: 818,
            dv: 205,
            vth: 256,
            bias_mant: 0,
            bias_exp: 0
        }
    );
    assert_eq!(net.layers[idx("conv_c")].neuron, if_neuron(1.0));
    assert_eq!(net.layers[idx("pool")].neuron, Neuron::None);
    let Op::Pool(p) = &net.layers[idx("pool")].op else {
        panic!()
    };
    assert_eq!(p.kind, PoolKind::Avg);
    assert_eq!(
        net.layers[idx("scale")].op,
        Op::Scale {
            factors: vec![0.5; 10]
        }
    );
    // An IF after a scale has no weight layer to join: an identity scale carries it.
    let last = &net.layers[idx("if_out")];
    assert_eq!(last.op, Op::Scale { factors: vec![1.0] });
    assert_eq!(last.neuron, if_neuron(1.0));
    assert_eq!(last.out_shape, Shape::new(10, 1, 1));
}

#[test]
fn non_square_kernel_uses_pytorch_shapes() {
    let net = ok("nonsquare.nir");
    assert_eq!(names(&net), ["conv"]);
    let l = &net.layers[0];
    let Op::Conv2d(c) = &l.op else { panic!() };
    assert_eq!(
        (c.kernel, c.stride, c.padding, c.dilation),
        ([3, 5], [2, 1], Padding::Explicit([1, 2]), [1, 2])
    );
    assert_eq!(l.in_shape, Shape::new(3, 20, 17));
    // floor((20 + 2 - 2 - 1) / 2) + 1 = 10, floor((17 + 4 - 8 - 1) / 1) + 1 = 13.
    assert_eq!(l.out_shape, Shape::new(6, 10, 13));
    assert_eq!(l.weight.as_ref().unwrap().shape, vec![6, 3, 3, 5]);
}

#[test]
fn cycle_is_an_error_naming_the_loop() {
    let e = nir_error(&fixture("cycle.nir"));
    assert!(e.contains("cycle"), "{e}");
    assert!(
        e.contains("`fc1` -> `spk1` -> `fc2` -> `spk2` -> `fc1`"),
        "{e}"
    );
}

#[test]
fn dangling_edge_is_an_error_naming_the_missing_node() {
    let e = nir_error(&fixture("dangling.nir"));
    assert!(e.contains("`ghost`") && e.contains("dangling"), "{e}");
}

#[test]
fn unsupported_node_type_is_an_error_naming_the_node() {
    let e = nir_error(&fixture("unsupported.nir"));
    assert!(e.contains("`delay`") && e.contains("`Delay`"), "{e}");
}

#[test]
fn nan_weight_is_an_error_naming_the_node() {
    let e = nir_error(&fixture("nan_weight.nir"));
    assert!(e.contains("`fc2`") && e.contains("weight"), "{e}");
    assert!(e.contains("NaN") && e.contains("index 15"), "{e}");
}

#[test]
fn missing_and_non_hdf5_files_are_errors() {
    let dir = scratch("junk");
    let e = nir_error(&dir.join("absent.nir"));
    assert!(e.contains("cannot read"), "{e}");
    let text = dir.join("text.nir");
    std::fs::write(&text, "schema_version = 1\n").unwrap();
    let e = nir_error(&text);
    assert!(e.contains("HDF5"), "{e}");
    let empty = dir.join("empty.nir");
    std::fs::write(&empty, b"").unwrap();
    nir_error(&empty);
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn truncated_files_are_errors_not_panics() {
    let dir = scratch("truncated");
    for name in ["ball.nir", "branch.nir"] {
        let full = std::fs::read(fixture(name)).unwrap();
        let path = dir.join(name);
        // Every 1/64 of the file, plus the first bytes (superblock) one by one.
        let cuts = (0..64).map(|i| i * full.len() / 64).chain([
            1,
            7,
            8,
            9,
            24,
            47,
            48,
            95,
            96,
            full.len() - 1,
        ]);
        for cut in cuts {
            std::fs::write(&path, &full[..cut]).unwrap();
            nir_error(&path);
        }
    }
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn corrupt_files_never_panic() {
    let dir = scratch("corrupt");
    let full = std::fs::read(fixture("ball.nir")).unwrap();
    let path = dir.join("corrupt.nir");
    let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
    let mut next = || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x
    };
    let mut errors = 0;
    for _ in 0..300 {
        let mut bytes = full.clone();
        for _ in 0..4 {
            let r = next();
            let at = (r as usize) % bytes.len();
            bytes[at] = (r >> 40) as u8;
        }
        std::fs::write(&path, &bytes).unwrap();
        match catch_unwind(AssertUnwindSafe(|| load_nir(&path))) {
            Err(_) => panic!("load_nir panicked on a corrupt file"),
            // A flip inside weight data still loads.
            Ok(Ok(_)) => {}
            Ok(Err(ModelError::Nir { file, .. })) => {
                assert_eq!(file, path);
                errors += 1;
            }
            Ok(Err(e)) => panic!("expected ModelError::Nir, got {e:?}"),
        }
    }
    assert!(errors > 0);
    std::fs::remove_dir_all(dir).unwrap();
}
