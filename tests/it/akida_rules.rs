//! Refusals the Akida vendor tool makes, each probed on the akida 2.19.3 virtual AKD1000
//! (`model.map(AKD1000(), hw_only=True)`), and the same network just inside each rule
//! mapping cleanly, so a rule that fires on everything fails here.

use neurochip::chip;
use neurochip::map::{self, AkidaMode, MapOptions, Placement};
use neurochip::model::{InputKind, InputSpec, Network, Neuron, Op, Padding, Pool, PoolKind, Shape};
use rand::RngExt;

use crate::nets::*;

fn map_on(net: &Network, mode: AkidaMode) -> Placement {
    let chip = chip::load("akd1000").unwrap();
    map::map(
        &chip,
        net,
        &MapOptions {
            akida_mode: mode,
            ..MapOptions::default()
        },
    )
}

fn constraints(p: &Placement) -> Vec<String> {
    p.violations.iter().map(|v| v.constraint.clone()).collect()
}

fn max_pool(k: usize, s: usize) -> Op {
    Op::Pool(Pool {
        kind: PoolKind::Max,
        kernel: [k, k],
        stride: [s, s],
        padding: Padding::Same,
    })
}

/// InputData (4 bits) -> conv 3x3 (`f` filters, stride `s`) + `pool` -> conv 1x1.
fn data_net(shape: Shape, f: usize, s: usize, pool: Option<Op>) -> Network {
    let mut layers = vec![layer("conv", conv(f, 3, s, Padding::Same), Neuron::None)];
    match pool {
        Some(op) => layers.push(layer("pool", op, act(4, 1.0))),
        None => layers[0].neuron = act(4, 1.0),
    }
    layers.push(layer(
        "head",
        conv(8, 1, 1, Padding::Explicit([0, 0])),
        act(4, 1.0),
    ));
    let mut net = network("rules", shape, layers, 1, |_, r| {
        r.random_range(-7..=7) as f32
    });
    net.input_spec = InputSpec {
        bits: 4,
        kind: InputKind::Data,
    };
    net
}

/// The HRC (InputConvolutional, uint8) with a `k x k` kernel at stride `s`, optional max
/// pooling, then a CNP.
fn hrc_net(shape: Shape, k: usize, s: usize, pool: Option<Op>) -> Network {
    let mut layers = vec![layer("conv1", conv(8, k, s, Padding::Same), Neuron::None)];
    match pool {
        Some(op) => layers.push(layer("pool1", op, act(4, 1.0))),
        None => layers[0].neuron = act(4, 1.0),
    }
    layers.push(layer(
        "conv2",
        conv(8, 1, 1, Padding::Explicit([0, 0])),
        act(4, 1.0),
    ));
    let mut net = network("hrc-rules", shape, layers, 1, |i, r| {
        if i == 0 {
            r.random_range(-100..=100) as f32
        } else {
            r.random_range(-7..=7) as f32
        }
    });
    net.input_spec = InputSpec {
        bits: 8,
        kind: InputKind::Convolutional,
    };
    net
}

#[test]
fn hrc_input_lower_than_its_kernel_is_refused() {
    // Vendor: (5, 8, 1) with a 7x7 kernel: "Input first dimension size cannot be smaller
    // than kernel size"; (8, 5, 1) and (7, 7, 1) map.
    let p = map_on(
        &hrc_net(Shape::new(1, 5, 8), 7, 1, None),
        AkidaMode::Minimal,
    );
    let v = p
        .violations
        .iter()
        .find(|v| v.constraint == "input_smaller_than_kernel")
        .unwrap_or_else(|| panic!("{:?}", p.violations));
    assert_eq!(v.layer.as_deref(), Some("conv1"));
    assert_eq!((v.needed, v.limit), (Some(5.0), Some(7.0)));
    assert!(v.hint.as_deref().unwrap_or("").contains("at least 7 high"));
    for shape in [Shape::new(1, 8, 5), Shape::new(1, 7, 7)] {
        let p = map_on(&hrc_net(shape, 7, 1, None), AkidaMode::Minimal);
        assert!(p.ok, "{shape}: {:?}", p.violations);
    }
}

#[test]
fn max_pool_larger_than_the_input_is_refused() {
    // Vendor: a 2x2 max pool after a 3x3 conv over (1, 4, 8) or (4, 1, 8): "Pooling size
    // cannot be greater than input dimensions"; (2, 2, 8) maps, also at stride 2.
    for (h, w) in [(1, 4), (4, 1)] {
        let p = map_on(
            &data_net(Shape::new(8, h, w), 8, 1, Some(max_pool(2, 2))),
            AkidaMode::Minimal,
        );
        assert!(
            constraints(&p).contains(&"pool_larger_than_input".to_string()),
            "{h}x{w}: {:?}",
            p.violations
        );
        assert!(!p.ok);
    }
    for s in [1, 2] {
        let p = map_on(
            &data_net(Shape::new(8, 2, 2), 8, s, Some(max_pool(2, 2))),
            AkidaMode::Minimal,
        );
        assert!(p.ok, "stride {s}: {:?}", p.violations);
    }
}

#[test]
fn hrc_max_pool_needs_an_output_two_wide() {
    // Vendor: HRC 3x3 same stride 3 + 2x2 max pool over (12, 5, 1) gives (2, 1): "With max
    // pooling, output second dimension size must be at least 2"; (5, 12, 1) gives (1, 2)
    // and maps.
    let p = map_on(
        &hrc_net(Shape::new(1, 12, 5), 3, 3, Some(max_pool(2, 2))),
        AkidaMode::Minimal,
    );
    let v = p
        .violations
        .iter()
        .find(|v| v.constraint == "pool_larger_than_input")
        .unwrap_or_else(|| panic!("{:?}", p.violations));
    assert_eq!(v.layer.as_deref(), Some("conv1"));
    assert_eq!(v.needed, Some(1.0));
    let p = map_on(
        &hrc_net(Shape::new(1, 5, 12), 3, 3, Some(max_pool(2, 2))),
        AkidaMode::Minimal,
    );
    assert!(p.ok, "{:?}", p.violations);
}

#[test]
fn strided_max_pooling_split_spatially_is_refused() {
    // Vendor: (64, 16, 8) -> conv 3x3 s2 + max pool 2x2 needs 2 NPs (64 rows > 32): "Cannot
    // have convolution stride > 1 and max pooling if the layer is mapped on multiple NPs".
    let big = Shape::new(8, 64, 16);
    let p = map_on(
        &data_net(big, 16, 2, Some(max_pool(2, 2))),
        AkidaMode::Minimal,
    );
    let v = p
        .violations
        .iter()
        .find(|v| v.constraint == "pool_spatial_split")
        .unwrap_or_else(|| panic!("{:?}", p.violations));
    assert_eq!(v.layer.as_deref(), Some("conv"));
    assert_eq!(v.needed, Some(2.0));
    // The same layer at stride 1, or without pooling, maps on 2 NPs.
    for net in [
        data_net(big, 16, 1, Some(max_pool(2, 2))),
        data_net(big, 16, 2, None),
    ] {
        let p = map_on(&net, AkidaMode::Minimal);
        assert!(p.ok, "{:?}", p.violations);
        assert_eq!(p.layers[0].cores.len(), 2);
    }
    // A pool window larger than its stride, split spatially: "Cannot have pooling size >
    // pooling stride if the layer is mapped spatially on multiple NPs".
    let p = map_on(
        &data_net(big, 16, 1, Some(max_pool(2, 1))),
        AkidaMode::Minimal,
    );
    assert!(
        constraints(&p).contains(&"pool_spatial_split".to_string()),
        "{:?}",
        p.violations
    );
    // A split by filters is no spatial split: (16, 16, 32) -> 64 filters s2 + max pool on
    // 64 NPs in all-NPs mode maps on the vendor too.
    let p = map_on(
        &data_net(Shape::new(32, 16, 16), 64, 2, Some(max_pool(2, 2))),
        AkidaMode::AllNps,
    );
    assert!(p.ok, "{:?}", p.violations);
    assert!(p.layers[0].cores.len() > 1);
}

#[test]
fn global_average_pooling_over_more_than_32_rows_is_refused() {
    // Vendor: conv 3x3 + global average pooling over (33, 16, 8): "With average pooling,
    // input height cannot exceed 32"; (32, 16, 8) and (16, 300, 8) map.
    let p = map_on(
        &data_net(Shape::new(8, 33, 16), 16, 1, Some(Op::GlobalAvgPool)),
        AkidaMode::Minimal,
    );
    let v = p
        .violations
        .iter()
        .find(|v| v.constraint == "gap_input_height")
        .unwrap_or_else(|| panic!("{:?}", p.violations));
    assert_eq!((v.needed, v.limit), (Some(33.0), Some(32.0)));
    for shape in [Shape::new(8, 32, 16), Shape::new(8, 16, 300)] {
        let p = map_on(
            &data_net(shape, 16, 1, Some(Op::GlobalAvgPool)),
            AkidaMode::Minimal,
        );
        assert!(p.ok, "{shape}: {:?}", p.violations);
    }
}

/// InputData (4 bits, 16 x 16 x 32) -> `n` convolutions 3x3, 32 filters, one NP each.
fn chain(n: usize) -> Network {
    let layers = (0..n)
        .map(|i| layer(&format!("c{i}"), conv(32, 3, 1, Padding::Same), act(4, 1.0)))
        .collect();
    let mut net = network("chain", Shape::new(32, 16, 16), layers, 1, |_, r| {
        r.random_range(-7..=7) as f32
    });
    net.input_spec = InputSpec {
        bits: 4,
        kind: InputKind::Data,
    };
    net
}

fn map_chip(chip: &str, net: &Network) -> Placement {
    let chip = chip::load(chip).unwrap();
    map::map(
        &chip,
        net,
        &MapOptions {
            akida_mode: AkidaMode::Minimal,
            ..MapOptions::default()
        },
    )
}

#[test]
fn more_nps_than_the_device_has_run_as_passes_of_one_sequence() {
    // Vendor (akida 2.19.3, hw_only=True): 40 such layers on the AKD1500 (32 NPs) map as
    // ONE sequence of two passes (32 + 8 layers); 100 as passes of 32, 32, 32 and 4.
    let p = map_chip("akd1500", &chain(40));
    assert!(p.ok, "{:?}", p.violations);
    assert_eq!(p.resources.sequences, Some(1));
    let passes = p.resources.passes.as_ref().unwrap();
    let sizes: Vec<usize> = passes.iter().map(|x| x.layers.len()).collect();
    assert_eq!(sizes, [32, 8]);
    assert_eq!(passes[1].layers[0], "c32");
    assert_eq!(p.layers[32].pass, Some(2));
    assert_eq!(p.layers[31].pass, Some(1));
    // Each pass is reprogrammed every inference: the fixed clocks plus its bytes at the
    // chip's rate; a 3x3 x 32 x 32 filter set at 4 bits is 6,400 B on one NP.
    let chip = chip::load("akd1500").unwrap();
    let neurochip::chip::Family::Akida(a) = &chip.family else {
        unreachable!()
    };
    assert_eq!(passes[1].program_bytes, 8 * 6400);
    let want = a.pass_fixed_clocks + (8.0 * 6400.0 * a.pass_clocks_per_byte).ceil() as u64;
    assert_eq!(passes[1].reload_clocks, want);
    assert!(passes[0].reload_clocks > passes[1].reload_clocks);
    assert!(p.notes.iter().any(|n| n.contains("2 hardware passes")));
    let p = map_chip("akd1500", &chain(100));
    let sizes: Vec<usize> = p
        .resources
        .passes
        .as_ref()
        .unwrap()
        .iter()
        .map(|x| x.layers.len())
        .collect();
    assert_eq!(
        (p.resources.sequences, sizes),
        (Some(1), vec![32, 32, 32, 4])
    );
}

#[test]
fn without_multi_pass_a_second_sequence_adds_no_reload() {
    // Vendor: the AKD1000 (78 NPs) holds 40 such layers in one pass; 100 need two
    // sequences (78 + 22), each one pass, programmed once (nothing added per inference).
    let p = map_chip("akd1000", &chain(40));
    let passes = p.resources.passes.as_ref().unwrap();
    assert_eq!(passes.len(), 1);
    assert_eq!(
        (
            passes[0].layers.len(),
            passes[0].nps,
            passes[0].reload_clocks
        ),
        (40, 40, 0)
    );
    let p = map_chip("akd1000", &chain(100));
    let passes = p.resources.passes.as_ref().unwrap();
    assert_eq!(p.resources.sequences, Some(2));
    let got: Vec<(usize, usize, usize, u64)> = passes
        .iter()
        .map(|x| (x.sequence, x.pass, x.layers.len(), x.reload_clocks))
        .collect();
    assert_eq!(got, [(1, 1, 78, 0), (2, 1, 22, 0)]);
}

#[test]
fn map_json_reports_the_passes() {
    use crate::common::{neurochip, tempdir, write};
    let d = tempdir("akida-passes");
    let mut toml = String::from(
        "schema_version = 1\nname = \"chain\"\n[input]\nshape = [32, 16, 16]\nbits = 4\ntype = \"data\"\n[weights]\nseed = 1\n",
    );
    for i in 0..40 {
        toml += &format!(
            "[[layer]]\nname = \"c{i}\"\nkind = \"conv2d\"\nout_channels = 32\nkernel = 3\npadding = \"same\"\nneuron = {{ kind = \"akida\", act_bits = 4, act_step = 1.0, threshold = 0.0 }}\nquant = {{ weight_bits = 4, signed = true }}\n"
        );
    }
    let m = write(&d, "chain.toml", &toml);
    let r = neurochip(&[
        "map",
        "--chip",
        "akd1500",
        "--model",
        m.to_str().unwrap(),
        "--akida-mode",
        "minimal",
        "--json",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    let passes = v["resources"]["passes"].as_array().unwrap();
    assert_eq!(passes.len(), 2);
    assert_eq!(passes[1]["layers"].as_array().unwrap().len(), 8);
    assert_eq!(v["layers"][39]["pass"], 2);
    let reload: u64 = passes
        .iter()
        .map(|p| p["reload_clocks"].as_u64().unwrap())
        .sum();
    assert!(reload > 0);
}

#[test]
fn every_inference_pays_the_pass_reloads() {
    use neurochip::engine::{Engine, Frame, RunOptions};
    use neurochip::experiment::{layout_of, pass_reload_ps};
    let chip = chip::load("akd1500").unwrap();
    let net = chain(40);
    let p = map_chip("akd1500", &net);
    let reload = pass_reload_ps(&chip, &p);
    let clocks: u64 = p
        .resources
        .passes
        .as_ref()
        .unwrap()
        .iter()
        .map(|x| x.reload_clocks)
        .sum();
    // 400 MHz: 2,500 ps per clock.
    assert_eq!(reload, clocks * 2500);
    let layout = layout_of(&chip, &net, &p).unwrap();
    let f = Frame::new(
        Shape::new(32, 16, 16),
        (0..32 * 16 * 16).map(|i| (i % 16) as u32).collect(),
    )
    .unwrap();
    let lat = |ps: u64| {
        let opts = RunOptions {
            pass_reload_ps: ps,
            ..RunOptions::default()
        };
        Engine::new(&chip, &net, &layout, &opts)
            .unwrap()
            .simulate(&f, false)
            .unwrap()
            .stats
            .latency_ps
    };
    assert_eq!(lat(reload), lat(0) + reload);
    // One pass per sequence: nothing to reload.
    let chip = chip::load("akd1000").unwrap();
    assert_eq!(pass_reload_ps(&chip, &map_chip("akd1000", &net)), 0);
}

/// InputData (4 bits, 64 x 1 x 1) -> `convs` 1x1 convolutions of 64 filters (one NP each)
/// -> `fcs` fully-connected layers of 16 units (weights far inside an FNP3's SRAM).
fn fc_tail(convs: usize, fcs: usize) -> Network {
    let mut layers: Vec<_> = (0..convs)
        .map(|i| {
            layer(
                &format!("c{i}"),
                conv(64, 1, 1, Padding::Explicit([0, 0])),
                act(4, 1.0),
            )
        })
        .collect();
    layers.extend((0..fcs).map(|i| layer(&format!("fc{i}"), linear(16), act(4, 1.0))));
    let mut net = network("fc-tail", Shape::new(64, 1, 1), layers, 1, |_, r| {
        r.random_range(-7..=7) as f32
    });
    net.input_spec = InputSpec {
        bits: 4,
        kind: InputKind::Data,
    };
    net
}

/// Per NP role, how many NPs the placement's fully-connected layers hold.
fn fc_roles(p: &Placement) -> (usize, usize) {
    let fc = p.layers.iter().filter(|l| l.name.starts_with("fc"));
    let count = |role: &str| {
        fc.clone()
            .flat_map(|l| &l.np_types)
            .filter(|t| *t == role)
            .count()
    };
    (count("fnp3"), count("fnp2"))
}

#[test]
fn a_small_fully_connected_layer_falls_back_to_an_fnp2_when_no_fnp3_is_free() {
    // Vendor (akida 2.19.3, virtual AKD1000, Minimal, hw_only=True), layers in order:
    // 17 and 18 such layers take FNP3s only; 19 and 22 take the 18 FNP3s and 1 and 4 FNP2s;
    // after 55 / 56 / 57 / 58 one-NP convolutions, 20 of them take 18 / 18 / 17 / 16 FNP3s
    // and 2 / 2 / 3 / 4 FNP2s (the convolutions take the 56 CNP-only slots, then FNP3
    // slots, and leave the FNP2 slots to the last).
    for (convs, fcs, want) in [
        (0, 17, (17, 0)),
        (0, 18, (18, 0)),
        (0, 19, (18, 1)),
        (0, 22, (18, 4)),
        (55, 20, (18, 2)),
        (56, 20, (18, 2)),
        (57, 20, (17, 3)),
        (58, 20, (16, 4)),
    ] {
        let p = map_on(&fc_tail(convs, fcs), AkidaMode::Minimal);
        assert!(p.ok, "{convs} + {fcs}: {:?}", p.violations);
        assert_eq!(p.resources.sequences, Some(1), "{convs} + {fcs}");
        assert_eq!(fc_roles(&p), want, "{convs} + {fcs}");
    }
    // 23 need a 23rd FNP: the vendor refuses them with hw_only=True ("Not enough hardware
    // components of type FNP3"); on the single-pass AKD1000 that is a second sequence, as
    // for the CNPs.
    let p = map_on(&fc_tail(0, 23), AkidaMode::Minimal);
    assert_eq!(p.resources.sequences, Some(2));
    assert_eq!(fc_roles(&p), (19, 4));
}
