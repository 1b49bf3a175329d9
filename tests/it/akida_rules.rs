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
    layers.push(layer("head", conv(8, 1, 1, Padding::Same), act(4, 1.0)));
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
    layers.push(layer("conv2", conv(8, 1, 1, Padding::Same), act(4, 1.0)));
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
        .map(|i| layer(&format!("c{i}"), conv(64, 1, 1, Padding::Same), act(4, 1.0)))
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

// ------------------------------------------------------------------ differential probe
// Each case below is a mismatch class the differential probe found between neurochip and
// akida 2.19.3's virtual AKD1000 (`model.map(AKD1000(), hw_only=True, mode=...)` on random
// networks, the same network written as a neurochip model); the expected values are the
// vendor's. The networks are written in the native format, as the probe wrote them.

/// One layer of a probe network: (kind, filters or units, kernel, stride, padding, pool,
/// weight bits, activation bits (0: none)). `pool` is "", "max2" (2x2, stride 2) or "gap".
type ProbeLayer<'a> = (&'a str, usize, usize, usize, &'a str, &'a str, u32, u32);

/// A model in the native format: InputData of `bits` bits (or the HRC for `hrc`) of shape
/// `[c, h, w]`, then `layers`, a flatten ahead of the first fully-connected one.
fn probe_toml(c: usize, h: usize, w: usize, bits: u32, hrc: bool, layers: &[ProbeLayer]) -> String {
    let kind = if hrc { "convolutional" } else { "data" };
    let mut t = format!(
        "schema_version = 1\nname = \"probe\"\n[input]\nshape = [{c}, {h}, {w}]\nbits = {bits}\ntype = \"{kind}\"\n[weights]\nseed = 1\n"
    );
    let neuron = |a: u32| {
        if a == 0 {
            String::new()
        } else {
            format!("neuron = {{ kind = \"akida\", act_bits = {a}, act_step = 1.0 }}\n")
        }
    };
    let mut flat = false;
    for (i, &(k, f, ks, s, pad, pool, wb, a)) in layers.iter().enumerate() {
        let name = format!("l{i}");
        if k == "fc" {
            if !flat {
                t += "[[layer]]\nname = \"flatten\"\nkind = \"flatten\"\n";
                flat = true;
            }
            t += &format!(
                "[[layer]]\nname = \"{name}\"\nkind = \"linear\"\nout_features = {f}\nquant = {{ weight_bits = {wb} }}\n{}",
                neuron(a)
            );
            continue;
        }
        let kind = if k == "sep" {
            "separable_conv2d"
        } else {
            "conv2d"
        };
        let own = if pool.is_empty() {
            neuron(a)
        } else {
            String::new()
        };
        t += &format!(
            "[[layer]]\nname = \"{name}\"\nkind = \"{kind}\"\nout_channels = {f}\nkernel = {ks}\nstride = {s}\npadding = \"{pad}\"\nquant = {{ weight_bits = {wb} }}\n{own}"
        );
        match pool {
            "max2" => {
                t += &format!(
                    "[[layer]]\nname = \"{name}_pool\"\nkind = \"max_pool\"\nsize = 2\nstride = 2\npadding = \"{pad}\"\n{}",
                    neuron(a)
                )
            }
            "max1" => {
                t += &format!(
                    "[[layer]]\nname = \"{name}_pool\"\nkind = \"max_pool\"\nsize = 1\nstride = 1\npadding = \"{pad}\"\n{}",
                    neuron(a)
                )
            }
            "gap" => {
                t += &format!(
                    "[[layer]]\nname = \"{name}_pool\"\nkind = \"global_avg_pool\"\n{}",
                    neuron(a)
                )
            }
            _ => {}
        }
    }
    t
}

fn probe(
    tag: &str,
    (c, h, w, bits, hrc): (usize, usize, usize, u32, bool),
    layers: &[ProbeLayer],
    mode: AkidaMode,
) -> Placement {
    let d = crate::common::tempdir(&format!("akprobe-{tag}"));
    let path = crate::common::write(&d, "m.toml", &probe_toml(c, h, w, bits, hrc, layers));
    let net = neurochip::model::load(&path).unwrap();
    map_on(&net, mode)
}

fn nps_of(p: &Placement, layer: &str) -> usize {
    p.layers
        .iter()
        .find(|l| l.name == layer)
        .unwrap_or_else(|| panic!("no {layer}"))
        .cores
        .len()
}

fn role_of(p: &Placement, layer: &str) -> String {
    let l = p.layers.iter().find(|l| l.name == layer).unwrap();
    l.np_types.first().cloned().unwrap_or_default()
}

#[test]
fn one_input_channel_needs_an_even_number_of_filter_groups_per_np() {
    // Vendor, InputData 16x16x1 at 4 bits -> Conv2D 1x1, F filters: Minimal (one NP)
    // refuses 17, 24, 33, 40, 56 and 100 filters ("With one input channel, the number of
    // neurons per NP / 8 must be even") and maps 16, 25, 32, 48, 64 and 128; AllNps maps F
    // on the NPs below (17 never maps).
    let one = |f: usize, k: usize, kind: &str, c: usize, mode| {
        probe(
            &format!("c1-{f}-{k}-{kind}-{c}"),
            (c, 16, 16, 4, false),
            &[(kind, f, k, 1, "same", "", 4, 4)],
            mode,
        )
    };
    for (f, ok) in [
        (16, true),
        (17, false),
        (24, false),
        (25, true),
        (32, true),
        (33, false),
        (40, false),
        (48, true),
        (56, false),
        (64, true),
        (100, false),
        (128, true),
    ] {
        let p = one(f, 1, "conv", 1, AkidaMode::Minimal);
        assert_eq!(p.ok, ok, "{f}: {:?}", p.violations);
        if ok {
            assert_eq!(nps_of(&p, "l0"), 1, "{f}");
        } else {
            assert_eq!(constraints(&p), ["one_channel_filters"], "{f}");
        }
    }
    for (f, k, nps) in [
        (8, 1, 8),
        (9, 1, 9),
        (16, 1, 16),
        (24, 1, 2),
        (25, 1, 2),
        (32, 1, 3),
        (40, 1, 4),
        (48, 1, 1),
        (56, 1, 4),
        (64, 1, 2),
        (100, 1, 10),
        (128, 1, 4),
        (24, 3, 2),
        (32, 3, 3),
        (40, 3, 4),
    ] {
        let p = one(f, k, "conv", 1, AkidaMode::AllNps);
        assert!(p.ok, "{f} {k}x{k}: {:?}", p.violations);
        assert_eq!(nps_of(&p, "l0"), nps, "{f} {k}x{k}");
    }
    let p = one(17, 1, "conv", 1, AkidaMode::AllNps);
    assert!(constraints(&p).contains(&"one_channel_filters".to_string()));
    // Separable layers and two input channels: 24 and 40 filters take one NP each (AllNps).
    for (kind, c) in [("sep", 1), ("conv", 2)] {
        for f in [24, 40] {
            let p = one(f, 3, kind, c, AkidaMode::AllNps);
            assert!(p.ok, "{kind} {c}: {:?}", p.violations);
            assert_eq!(
                nps_of(&p, "l0"),
                f,
                "{kind} over {c} channel(s), {f} filters"
            );
        }
    }
}

#[test]
fn separable_weights_are_two_or_four_bits() {
    // Vendor: "Separable CNP weights bitwidth must be 2 or 4" for 1-bit weights; a plain
    // convolution takes 1-bit weights.
    for (kind, wb, ok) in [
        ("sep", 1, false),
        ("sep", 2, true),
        ("sep", 4, true),
        ("conv", 1, true),
    ] {
        let p = probe(
            &format!("sepbits-{kind}-{wb}"),
            (8, 8, 8, 4, false),
            &[(kind, 16, 3, 1, "same", "", wb, 4)],
            AkidaMode::Minimal,
        );
        assert_eq!(p.ok, ok, "{kind} {wb}: {:?}", p.violations);
        if !ok {
            assert_eq!(constraints(&p), ["weight_bits"]);
        }
    }
}

#[test]
fn separable_weight_memory_matches_the_vendor_at_two_and_four_bits() {
    use neurochip::map::akida::separable_weight_bytes;
    // Probed on akida 2.19.3, virtual AKD1000: `mem_info.weight_size` of one
    // SeparableConvolutional layer on one NP (cin, k, weight bits, filters, bytes). At 2 bits
    // a 3x3 kernel takes half a word a channel, 5x5 one word, 7x7 three; the depthwise part
    // rounds up to 8 words (1, 2, 65 channels), and a partial group of 8 filters costs 32 bits
    // at 2 bits (9 filters: 4,000 B, 16: 2,400 B).
    for (cin, k, wb, f, bytes) in [
        (256, 3, 2, 8, 2_400),
        (256, 3, 2, 9, 4_000),
        (256, 3, 2, 16, 2_400),
        (256, 3, 2, 64, 5_600),
        (256, 5, 2, 8, 3_200),
        (256, 7, 2, 8, 6_400),
        (1, 3, 2, 8, 57),
        (2, 3, 2, 8, 63),
        (65, 3, 2, 8, 657),
        (100, 3, 2, 8, 975),
        (3, 7, 2, 8, 119),
        (63, 5, 2, 8, 794),
        (1024, 3, 2, 144, 41_600),
        (256, 3, 4, 8, 3_200),
        (2, 3, 4, 8, 63),
        (60, 3, 4, 8, 775),
        (65, 3, 4, 8, 857),
        (100, 3, 4, 8, 1_275),
        (256, 7, 4, 8, 12_800),
    ] {
        assert_eq!(
            separable_weight_bytes(cin, k, wb, f),
            bytes,
            "{cin} channels, {k}x{k}, {wb} bits, {f} filters"
        );
    }
    // The mapper: 1024 channels at 2 bits (vendor NP counts). 3x3: 144 filters on one NP, 130
    // and 145 on two; 5x5: 144 on one (the old per-channel packing needed two), 145 on two.
    for (k, f, nps) in [
        (3, 130, 2),
        (3, 144, 1),
        (3, 145, 2),
        (5, 144, 1),
        (5, 145, 2),
    ] {
        let p = probe(
            &format!("sep2-{k}-{f}"),
            (1024, 8, 8, 4, false),
            &[("sep", f, k, 1, "same", "", 2, 4)],
            AkidaMode::Minimal,
        );
        assert!(p.ok, "{k}x{k}, {f}: {:?}", p.violations);
        assert_eq!(nps_of(&p, "l0"), nps, "{k}x{k}, {f} filters");
    }
}

#[test]
fn global_average_pooling_needs_a_convolution_output_three_wide() {
    // Vendor, InputData (8 channels) -> conv or separable 3x3 + global average pooling ->
    // FC 4: "When using Global Average Pooling, the output of the convolution must have at
    // least 3 rows" refuses outputs (h x w) 8x2, 3x2 and 5x1; 2x8, 2x3, 1x5, 3x3 map.
    for kind in ["conv", "sep"] {
        for (h, w, ok) in [
            (8, 2, false),
            (3, 2, false),
            (5, 1, false),
            (2, 8, true),
            (2, 3, true),
            (1, 5, true),
            (3, 3, true),
        ] {
            let p = probe(
                &format!("gap-{kind}-{h}-{w}"),
                (8, h, w, 4, false),
                &[
                    (kind, 16, 3, 1, "same", "gap", 4, 4),
                    ("fc", 4, 0, 0, "", "", 4, 0),
                ],
                AkidaMode::Minimal,
            );
            assert_eq!(p.ok, ok, "{kind} {h}x{w}: {:?}", p.violations);
            if !ok {
                assert_eq!(constraints(&p), ["gap_input_width"], "{kind} {h}x{w}");
            }
        }
    }
}

#[test]
fn cnp_padding_valid_is_refused_even_for_a_1x1_kernel() {
    // Vendor: "Only padding same is supported" for Padding.Valid at 1x1 and 3x3.
    for k in [1, 3] {
        for (pad, ok) in [("valid", false), ("same", true)] {
            let p = probe(
                &format!("pad-{k}-{pad}"),
                (8, 8, 8, 4, false),
                &[("conv", 16, k, 1, pad, "", 4, 4)],
                AkidaMode::Minimal,
            );
            assert_eq!(p.ok, ok, "{k}x{k} {pad}: {:?}", p.violations);
        }
    }
}

#[test]
fn input_data_feeds_a_fully_connected_layer_directly() {
    // Vendor: InputData 40x6x8 of 4 bits -> FullyConnected 64 maps (on an FNP2: 1920 inputs
    // x 64 units at 4 bits do not fit an FNP3), then FC 10 on an FNP3. A flatten ahead of
    // the first FC is not an activation of 32 bits.
    let p = probe(
        "data-fc",
        (8, 40, 6, 4, false),
        &[
            ("fc", 64, 0, 0, "", "", 4, 2),
            ("fc", 10, 0, 0, "", "", 4, 4),
        ],
        AkidaMode::Minimal,
    );
    assert!(p.ok, "{:?}", p.violations);
    assert_eq!(
        (role_of(&p, "l0"), role_of(&p, "l1")),
        ("fnp2".into(), "fnp3".into())
    );
    // 8-bit InputData is still too wide for an FNP.
    let p = probe(
        "data8-fc",
        (8, 40, 6, 8, false),
        &[("fc", 64, 0, 0, "", "", 4, 2)],
        AkidaMode::Minimal,
    );
    assert!(constraints(&p).contains(&"fnp_input_bits".to_string()));
}

#[test]
fn hrc_max_pool_width_is_the_pools_own_output() {
    // Vendor: 16x43 (1 channel) -> InputConvolutional 3x3 stride 3 valid + a 1x1 max pool
    // (output 5x14) -> FullyConnected 1 maps; the flatten folded after the pool is 1 wide
    // but is not the pool's output.
    let p = probe(
        "hrc-pool-flat",
        (1, 16, 43, 8, true),
        &[
            ("conv", 16, 3, 3, "valid", "max1", 8, 4),
            ("fc", 1, 0, 0, "", "", 1, 2),
        ],
        AkidaMode::Minimal,
    );
    assert!(p.ok, "{:?}", p.violations);
}

#[test]
fn fully_connected_inputs_take_blocks_of_32() {
    // Vendor (`mem_info.weight_size` of FullyConnected layers, 4-bit weights): a unit takes
    // 40 B from 1 to 32 inputs, 64 B at 33..64; at 2 inputs 1025 units stay on an FNP3 and
    // 1100 go to an FNP2; at 64 inputs 512 units fit an FNP3 and 1000 do not.
    for (n_in, units, role) in [
        (2, 1025, "fnp3"),
        (2, 1100, "fnp2"),
        (8, 1100, "fnp2"),
        (64, 512, "fnp3"),
        (64, 1000, "fnp2"),
    ] {
        let p = probe(
            &format!("fc-{n_in}-{units}"),
            (n_in, 1, 1, 4, false),
            &[("fc", units, 0, 0, "", "", 4, 4)],
            AkidaMode::Minimal,
        );
        assert!(p.ok, "{n_in} x {units}: {:?}", p.violations);
        assert_eq!(role_of(&p, "l0"), role, "{n_in} inputs x {units} units");
    }
    use neurochip::map::akida::fnp3_bytes;
    assert_eq!(fnp3_bytes(1, 64, 4), fnp3_bytes(32, 64, 4));
    assert!(fnp3_bytes(33, 64, 4) > fnp3_bytes(32, 64, 4));
}

#[test]
fn spatial_parts_take_an_even_number_of_rows() {
    // Vendor, InputData at 4 bits -> Conv2D, Minimal (spatial partitions of the mapped
    // layer): 64 channels x 100 columns, 1x1: at most 12 rows a part (38 rows: 4 NPs, 62: 6,
    // 110: 10, 134: 12, 158: 14; 26 rows: 2 NPs of 50 columns). 128 x 110 x 85 at 3x3
    // with 24 filters: 20 NPs (10 x 2).
    for (c, h, w, k, bits, f, nps) in [
        (64, 38, 100, 1, 4, 8, 4),
        (64, 62, 100, 1, 4, 8, 6),
        (64, 110, 100, 1, 4, 8, 10),
        (64, 134, 100, 1, 4, 8, 12),
        (64, 158, 100, 1, 4, 8, 14),
        (64, 26, 100, 1, 4, 8, 2),
        (128, 110, 85, 3, 4, 24, 20),
        (64, 100, 100, 3, 4, 8, 10),
        (256, 100, 100, 3, 4, 8, 40),
    ] {
        let p = probe(
            &format!("sp-{c}-{h}-{w}-{k}"),
            (c, h, w, bits, false),
            &[("conv", f, k, 1, "same", "", 4, 4)],
            AkidaMode::Minimal,
        );
        assert!(p.ok, "{c}x{h}x{w}: {:?}", p.violations);
        assert_eq!(nps_of(&p, "l0"), nps, "{c} x {h} x {w}, {k}x{k}");
    }
}

#[test]
fn spatial_parts_pack_each_channels_rows_into_bytes() {
    // Probed on akida 2.19.3, virtual AKD1000, InputData -> Conv2D (8 filters, `same`),
    // Minimal: NP count of the layer. A part's column holds each channel's rows packed into
    // whole bytes (8 rows a byte at 1 bit), so 1-bit layers split more than a bit-exact model
    // says (256 x 89 x 296: 24 NPs, 12 x 2 parts of 8 rows; that model gave 20), and a 2-way
    // cut adds (k - 1) / 2 halo, not k - 1, so some 3x3..7x7 layers split less (128 x 58 x 273
    // at 3x3, 4 bits: 28, that model gave 30).
    for (c, h, w, k, bits, nps) in [
        (256, 89, 296, 1, 1, 24),
        (256, 16, 100, 1, 1, 2),
        (256, 32, 100, 1, 1, 3),
        (256, 33, 100, 1, 1, 4),
        (192, 40, 100, 1, 1, 3),
        (384, 40, 100, 1, 1, 5),
        (128, 106, 285, 1, 1, 14),
        (64, 99, 206, 7, 1, 6),
        (128, 58, 273, 3, 4, 28),
        (144, 51, 65, 7, 4, 10),
        (198, 61, 163, 3, 4, 30),
        (256, 102, 47, 3, 2, 10),
        (64, 20, 100, 3, 4, 2),
        (64, 24, 100, 3, 4, 2),
        (64, 28, 100, 3, 4, 3),
        (64, 24, 100, 3, 2, 1),
        (64, 26, 100, 3, 2, 2),
    ] {
        let p = probe(
            &format!("spb-{c}-{h}-{w}-{k}-{bits}"),
            (c, h, w, bits, false),
            &[("conv", 8, k, 1, "same", "", 4, 4)],
            AkidaMode::Minimal,
        );
        assert!(p.ok, "{c}x{h}x{w}: {:?}", p.violations);
        assert_eq!(
            nps_of(&p, "l0"),
            nps,
            "{c} x {h} x {w}, {k}x{k}, {bits} bits"
        );
    }
    // The vendor's `mem_info.input_size` where the rows are not cut (one part, or parts of
    // whole columns): 10 x 10 over 1, 2, 3, 5, 9 channels at 4 bits (a column's channels
    // round up to 4 B), 8 x 10 x 10 at 1 and 2 bits, and 64 x 24 x 100 at 3x3 in two parts of
    // 50 columns plus one of halo.
    let input_bytes = |c: usize, h: usize, w: usize, k: usize, bits: u32| {
        let p = probe(
            &format!("spi-{c}-{h}-{w}-{k}-{bits}"),
            (c, h, w, bits, false),
            &[("conv", 8, k, 1, "same", "", 4, 4)],
            AkidaMode::Minimal,
        );
        let l = p.layers.iter().find(|l| l.name == "l0").unwrap();
        l.np_input_bytes
    };
    for (c, h, w, k, bits, bytes) in [
        (1, 10, 10, 1, 4, 80),
        (2, 10, 10, 1, 4, 120),
        (3, 10, 10, 1, 4, 160),
        (5, 10, 10, 1, 4, 280),
        (9, 10, 10, 1, 4, 480),
        (8, 10, 10, 1, 1, 160),
        (8, 8, 10, 1, 1, 80),
        (8, 10, 10, 1, 2, 240),
        (64, 24, 100, 3, 4, 39_168),
    ] {
        assert_eq!(
            input_bytes(c, h, w, k, bits),
            Some(bytes),
            "{c} x {h} x {w}, {k}x{k}, {bits} bits"
        );
    }
}

#[test]
fn a_multi_pass_chip_does_not_reuse_its_fnp2_in_a_later_pass() {
    // Vendor, AKD1500 (one FNP2), Minimal, InputData 1x1x64 at 4 bits: two FullyConnected
    // layers of 2000 units (FNP2 each) are refused with hw_only=True ("Not enough hardware
    // components of type FNP2") and map as 2 sequences otherwise; 40 1x1 convolutions of 64
    // filters then one such layer map as one sequence of 2 passes (the FC on the FNP2 in
    // pass 2), then two as 2 sequences; one large FC, 9 small ones (16 units): one sequence,
    // 2 passes (7 FNP3s, then 2 FNP3s in pass 2).
    let d = crate::common::tempdir("akprobe-fnp2-passes");
    let model = |tag: &str, convs: usize, fcs: &[usize], input: [usize; 3]| {
        let mut layers: Vec<ProbeLayer> = (0..convs)
            .map(|_| ("conv", 64, 1, 1, "same", "", 4, 4))
            .collect();
        layers.extend(fcs.iter().map(|&u| ("fc", u, 0, 0, "", "", 4, 4)));
        let [c, h, w] = input;
        let path = crate::common::write(
            &d,
            &format!("{tag}.toml"),
            &probe_toml(c, h, w, 4, false, &layers),
        );
        map_chip("akd1500", &neurochip::model::load(&path).unwrap())
    };
    let seq_pass = |p: &Placement, l: &str| {
        let l = p.layers.iter().find(|x| x.name == l).unwrap();
        (l.sequence, l.pass)
    };
    let p = model("two", 0, &[2000, 2000], [64, 1, 1]);
    assert_eq!(p.resources.sequences, Some(2));
    assert_eq!(seq_pass(&p, "l1"), (Some(2), Some(1)));
    let p = model("convs-one", 40, &[2000], [64, 4, 4]);
    assert_eq!(p.resources.sequences, Some(1));
    assert_eq!(seq_pass(&p, "l40"), (Some(1), Some(2)));
    assert_eq!(role_of(&p, "l40"), "fnp2");
    let p = model("convs-two", 40, &[2000, 2000], [64, 4, 4]);
    assert_eq!(p.resources.sequences, Some(2));
    assert_eq!(seq_pass(&p, "l41"), (Some(2), Some(1)));
    let mut fcs = vec![2000];
    fcs.extend([16; 9]);
    let p = model("small", 0, &fcs, [64, 1, 1]);
    assert_eq!(p.resources.sequences, Some(1));
    assert_eq!(seq_pass(&p, "l8"), (Some(1), Some(2)));
    assert_eq!(role_of(&p, "l8"), "fnp3");
    fcs.truncate(9);
    fcs.push(2000);
    let p = model("small-two", 0, &fcs, [64, 1, 1]);
    assert_eq!(p.resources.sequences, Some(2));
    assert_eq!(seq_pass(&p, "l9"), (Some(2), Some(1)));
}
