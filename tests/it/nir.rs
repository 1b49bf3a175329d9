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

/// A NIR-shaped HDF5 file written with hdf5-pure's own writer, for error cases the Python
/// fixtures do not cover.
#[derive(Default)]
struct Graph {
    version: Option<&'static str>,
    version_attr: bool,
    nodes: Vec<RawNode>,
    edges: Vec<(String, String)>,
    src_dst: bool,
}

/// Name, type, parameters.
type RawNode = (String, String, Vec<(String, Field)>);

enum Field {
    Num(Vec<u64>, Vec<f64>),
    Str(&'static str),
}

fn num(shape: &[u64], data: &[f64]) -> Field {
    Field::Num(shape.to_vec(), data.to_vec())
}

impl Graph {
    fn new() -> Graph {
        Graph {
            version: Some("1.0.8"),
            ..Graph::default()
        }
    }

    fn node(mut self, name: &str, kind: &str, fields: Vec<(&str, Field)>) -> Graph {
        let fields = fields
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect();
        self.nodes.push((name.into(), kind.into(), fields));
        self
    }

    fn input(self, name: &str, shape: &[f64]) -> Graph {
        self.node(
            name,
            "Input",
            vec![("shape", num(&[shape.len() as u64], shape))],
        )
    }

    fn output(self, name: &str, shape: &[f64]) -> Graph {
        self.node(
            name,
            "Output",
            vec![("shape", num(&[shape.len() as u64], shape))],
        )
    }

    fn linear(self, name: &str, out: u64, inp: u64) -> Graph {
        let w = vec![0.25; (out * inp) as usize];
        self.node(name, "Linear", vec![("weight", num(&[out, inp], &w))])
    }

    fn if_node(self, name: &str, n: u64) -> Graph {
        let ones = vec![1.0; n as usize];
        self.node(
            name,
            "IF",
            vec![
                ("r", num(&[n], &ones)),
                ("v_threshold", num(&[n], &ones)),
                ("v_reset", num(&[n], &vec![0.0; n as usize])),
            ],
        )
    }

    fn edge(mut self, a: &str, b: &str) -> Graph {
        self.edges.push((a.into(), b.into()));
        self
    }

    fn chain(mut self, names: &[&str]) -> Graph {
        for p in names.windows(2) {
            self = self.edge(p[0], p[1]);
        }
        self
    }

    fn write(&self, dir: &Path, file: &str) -> PathBuf {
        let mut fb = hdf5_pure::FileBuilder::new();
        if let Some(v) = self.version {
            if self.version_attr {
                fb.set_attr("version", hdf5_pure::AttrValue::String(v.into()));
            } else {
                fb.create_dataset("version").with_vlen_strings(&[v]);
            }
        }
        let mut g = fb.create_group("node");
        g.create_dataset("type").with_vlen_strings(&["NIRGraph"]);
        let mut nodes = g.create_group("nodes");
        for (name, kind, fields) in &self.nodes {
            let mut ng = nodes.create_group(name);
            ng.create_dataset("type")
                .with_vlen_strings(&[kind.as_str()]);
            for (k, v) in fields {
                match v {
                    Field::Num(shape, data) => {
                        ng.create_dataset(k).with_f64_data(data).with_shape(shape);
                    }
                    Field::Str(s) => {
                        ng.create_dataset(k).with_vlen_strings(&[s]);
                    }
                }
            }
            nodes.add_group(ng.finish());
        }
        g.add_group(nodes.finish());
        if self.src_dst {
            let mut e = g.create_group("edges");
            let src: Vec<&str> = self.edges.iter().map(|p| p.0.as_str()).collect();
            let dst: Vec<&str> = self.edges.iter().map(|p| p.1.as_str()).collect();
            e.create_dataset("src").with_vlen_strings(&src);
            e.create_dataset("dst").with_vlen_strings(&dst);
            g.add_group(e.finish());
        } else {
            let flat: Vec<&str> = self
                .edges
                .iter()
                .flat_map(|p| [p.0.as_str(), p.1.as_str()])
                .collect();
            g.create_dataset("edges")
                .with_vlen_strings(&flat)
                .with_shape(&[self.edges.len() as u64, 2]);
        }
        fb.add_group(g.finish());
        let path = dir.join(file);
        std::fs::write(&path, fb.finish().unwrap()).unwrap();
        path
    }
}

/// input [8] -> fc (6x8) -> spk -> output [6].
fn mlp() -> Graph {
    Graph::new()
        .input("input", &[8.0])
        .linear("fc", 6, 8)
        .if_node("spk", 6)
        .output("output", &[6.0])
        .chain(&["input", "fc", "spk", "output"])
}

#[test]
fn rust_written_graph_loads_with_either_edge_layout() {
    let dir = scratch("layouts");
    for (src_dst, attr) in [(false, false), (true, true)] {
        let mut g = mlp();
        g.src_dst = src_dst;
        g.version_attr = attr;
        let net = load_nir(&g.write(&dir, "mlp.nir")).unwrap();
        assert_eq!(names(&net), ["fc"]);
        assert_eq!(net.input, Shape::new(8, 1, 1));
        assert_eq!(net.layers[0].neuron, if_neuron(1.0));
    }
    // No version at all is accepted (older writers).
    let mut g = mlp();
    g.version = None;
    assert!(load_nir(&g.write(&dir, "noversion.nir")).is_ok());
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn neuron_stays_separate_when_its_weight_layer_fans_out() {
    let dir = scratch("fanout");
    let g = mlp().output("raw", &[6.0]).edge("fc", "raw");
    let net = load_nir(&g.write(&dir, "fanout.nir")).unwrap();
    assert_eq!(names(&net), ["fc", "spk"]);
    assert_eq!(net.layers[0].neuron, Neuron::None);
    assert_eq!(net.layers[1].op, Op::Scale { factors: vec![1.0] });
    assert_eq!(net.layers[1].neuron, if_neuron(1.0));
    assert_eq!(net.layers[1].inputs, vec![0]);
    // `Network::outputs` lists layers nobody reads: the `raw` tap on `fc` is not one.
    assert_eq!(net.outputs(), vec![1]);
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn inconsistent_graphs_are_errors_naming_the_node() {
    let dir = scratch("bad");
    let conv = |input_shape: &[f64]| {
        Graph::new()
            .input("input", &[1.0, 8.0, 8.0])
            .node(
                "conv",
                "Conv2d",
                vec![
                    ("weight", num(&[2, 1, 3, 3], &[0.5; 18])),
                    ("bias", num(&[2], &[0.0, 0.0])),
                    ("stride", num(&[2], &[1.0, 1.0])),
                    ("padding", Field::Str("full")),
                    ("dilation", num(&[2], &[1.0, 1.0])),
                    ("groups", num(&[], &[1.0])),
                    ("input_shape", num(&[2], input_shape)),
                ],
            )
            .output("output", &[2.0, 6.0, 6.0])
            .chain(&["input", "conv", "output"])
    };
    let mut version2 = mlp();
    version2.version = Some("2.0.0");
    let cases: Vec<(&str, Graph, &[&str])> = vec![
        (
            "output_shape",
            mlp().node("output", "Output", vec![("shape", num(&[1], &[5.0]))]),
            &["`output`", "[5]", "6x1x1"],
        ),
        (
            "in_features",
            Graph::new()
                .input("input", &[8.0])
                .linear("fc", 6, 7)
                .output("output", &[6.0])
                .chain(&["input", "fc", "output"]),
            &["`fc`", "[6, 7]", "[6, 8]"],
        ),
        ("padding", conv(&[8.0, 8.0]), &["`conv`", "padding", "full"]),
        (
            "two_inputs",
            mlp().input("input2", &[8.0]).edge("input2", "fc"),
            &["2 Input nodes", "`input2`"],
        ),
        (
            "no_input",
            Graph::new()
                .linear("fc", 6, 8)
                .output("output", &[6.0])
                .chain(&["fc", "output"]),
            &["no Input"],
        ),
        (
            "input_sum",
            Graph::new()
                .input("input", &[8.0])
                .linear("fc1", 8, 8)
                .linear("fc2", 8, 8)
                .output("output", &[8.0])
                .chain(&["input", "fc1", "fc2", "output"])
                .edge("input", "fc2"),
            &["`fc2`", "network input"],
        ),
        ("version", version2, &["version `2.0.0`"]),
        (
            "island",
            mlp().linear("island", 3, 3),
            &["`island`", "not reachable"],
        ),
        (
            "nested",
            mlp().node("sub", "NIRGraph", vec![]).edge("spk", "sub"),
            &["`sub`", "`NIRGraph` is not supported"],
        ),
        (
            "duplicate_edge",
            mlp().edge("fc", "spk"),
            &["`fc` -> `spk`", "twice"],
        ),
        (
            "neuron_shape",
            Graph::new()
                .input("input", &[8.0])
                .linear("fc", 6, 8)
                .if_node("spk", 5)
                .output("output", &[6.0])
                .chain(&["input", "fc", "spk", "output"]),
            &["`spk`", "[5]", "6x1x1"],
        ),
        (
            "missing_weight",
            mlp().node("fc", "Linear", vec![]),
            &["`fc`", "missing field `weight`"],
        ),
        (
            "output_feeds",
            mlp().linear("after", 6, 6).edge("output", "after"),
            &["Output node `output` has outgoing edges"],
        ),
    ];
    for (tag, mut g, wants) in cases {
        // A later node with the same name replaces the earlier one.
        let mut seen = std::collections::BTreeMap::new();
        for n in g.nodes.drain(..) {
            seen.insert(n.0.clone(), n);
        }
        g.nodes = seen.into_values().collect();
        let path = g.write(&dir, &format!("{tag}.nir"));
        let e = nir_error(&path);
        for w in wants {
            assert!(e.contains(w), "{tag}: `{w}` not in: {e}");
        }
    }
    // A conv whose declared input_shape disagrees with the graph.
    let mut g = conv(&[9.0, 9.0]);
    g.nodes[1].2[3] = ("padding".into(), num(&[2], &[0.0, 0.0]));
    let e = nir_error(&g.write(&dir, "conv_input.nir"));
    assert!(
        e.contains("`conv`") && e.contains("[9, 9]") && e.contains("1x8x8"),
        "{e}"
    );
    // ... and with the right one it loads, zero bias dropped.
    let mut g = conv(&[8.0, 8.0]);
    g.nodes[1].2[3] = ("padding".into(), Field::Str("valid"));
    let net = load_nir(&g.write(&dir, "conv_ok.nir")).unwrap();
    assert_eq!(net.layers[0].out_shape, Shape::new(2, 6, 6));
    assert_eq!(net.layers[0].bias, None);
    // An HDF5 file that is not NIR.
    let mut fb = hdf5_pure::FileBuilder::new();
    fb.create_dataset("x").with_f64_data(&[1.0]);
    let path = dir.join("plain.nir");
    std::fs::write(&path, fb.finish().unwrap()).unwrap();
    let e = nir_error(&path);
    assert!(e.contains("not a NIR file"), "{e}");
    std::fs::remove_dir_all(dir).unwrap();
}
