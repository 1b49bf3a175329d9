//! DynapCNN / Speck mapping and quantisation rules, each expected value taken from sinabs
//! 3.1.3 (`DynapcnnNetwork(..., discretize=True)`, `make_config(chip_layers_ordering="auto",
//! device="speck2fmodule")`, `memory_summary()`, the discretised `conv_layer` and
//! `spk_layer`) on the same network: the differential probe of 2026-12-25 (600 random
//! sequential networks; samna 0.48.6 itself could not be installed, so its
//! `validate_configuration` was not part of it). One test per class of disagreement the probe
//! found, plus placements where max-flow picks cores out of order.

use std::path::PathBuf;

use neurochip::chip;
use neurochip::map::{self, InputSource, MapOptions, Placement};
use neurochip::model::{self, infer_shapes, Network, Padding, PoolKind, Shape, Tensor};
use neurochip::neuron::{dynapcnn, HwNet, HwNeuron};

use crate::common::{tempdir, write};
use crate::nets::{conv, layer, msif, pool};

fn map_toml(name: &str, text: &str, source: InputSource) -> Placement {
    let dir = tempdir(name);
    let path = write(&dir, "m.toml", text);
    let net = model::load(&path).unwrap();
    let chip = chip::load("speck2f").unwrap();
    map::map(
        &chip,
        &net,
        &MapOptions {
            input_source: source,
            ..MapOptions::default()
        },
    )
}

fn constraints(p: &Placement) -> Vec<&str> {
    p.violations.iter().map(|v| v.constraint.as_str()).collect()
}

/// `(kernel, neuron, bias)` words and the core of each weight layer.
fn placed(p: &Placement) -> Vec<(u64, u64, u64, Vec<usize>)> {
    p.layers
        .iter()
        .filter(|l| l.kernel_memory.is_some())
        .map(|l| {
            (
                l.kernel_memory.unwrap(),
                l.neuron_memory.unwrap(),
                l.bias_memory.unwrap(),
                l.cores.clone(),
            )
        })
        .collect()
}

const HEAD: &str = "schema_version = 1\nname = \"probe\"\n[weights]\nseed = 1\n";

#[test]
fn quantisation_scale_is_torchs_reciprocal_times_the_bound() {
    // sinabs computes 127 / max|w| as reciprocal(max) * 127 (torch's `__rtruediv__`):
    // 5080.0024, one ulp above the quotient, so 0.012893694 * scale = 65.50001 -> 66 (with
    // the quotient, 5080.0020: 65.49999 -> 65). max|w| is 0.024999989 (f32 0.02499999).
    // sinabs gave weights [66, 127, -127], threshold 1092, min_v -15397.
    let q = dynapcnn::quantize(
        &[0.012_893_694, 0.024_999_99, -0.024_999_99],
        None,
        0.215,
        Some(-3.031),
        model::Reset::Subtract,
        true,
    )
    .unwrap();
    assert_eq!(q.scale, 5_080.002_4_f32);
    assert_eq!(q.weight, vec![66, 127, -127]);
    assert_eq!(q.params.threshold, 1092);
    assert_eq!(q.params.min_v, -15397);
}

/// conv 1->1 1x1 (w 0.5) -> IF -> `pools` -> conv 1->2 1x1 (w 0.3, -0.7) -> IF, all IF at
/// threshold 1, min_v -1, input 1x8x8.
fn two_layer(pools: &[(PoolKind, usize)]) -> Network {
    let mut layers = vec![layer(
        "c1",
        conv(1, 1, 1, Padding::Explicit([0, 0])),
        msif(1.0),
    )];
    for (i, &(kind, k)) in pools.iter().enumerate() {
        layers.push(layer(
            &format!("p{i}"),
            pool(kind, k, Padding::Explicit([0, 0])),
            model::Neuron::None,
        ));
    }
    layers.push(layer(
        "c2",
        conv(2, 1, 1, Padding::Explicit([0, 0])),
        msif(1.0),
    ));
    for (i, l) in layers.iter_mut().enumerate() {
        l.inputs = if i == 0 { vec![] } else { vec![i - 1] };
    }
    let input = Shape::new(1, 8, 8);
    infer_shapes(&PathBuf::from("hand"), input, &mut layers).unwrap();
    layers[0].weight = Some(Tensor {
        shape: vec![1, 1, 1, 1],
        data: vec![0.5],
    });
    let last = layers.len() - 1;
    layers[last].weight = Some(Tensor {
        shape: vec![2, 1, 1, 1],
        data: vec![0.3, -0.7],
    });
    Network {
        name: "hand".into(),
        source: PathBuf::from("hand.toml"),
        input,
        input_spec: Default::default(),
        readout: Default::default(),
        layers,
        seed: None,
    }
}

#[test]
fn consecutive_poolings_are_one_pooling_of_the_product_size() {
    // sinabs merges them (`consolidate_dest_pooling`): pool [[4, 4]] on core 0, the next
    // layer's input 1x2x2, and the average factors multiplied (1/4 * 1/4 = 1/16) into the
    // next layer's weights before discretisation: [55, -128], threshold 2926, min_v -2926,
    // exactly as one 4x4 average pooling. A sum pooling contributes no factor: sum 2 then
    // avg 2 gives threshold 731.
    let chip = chip::load("speck2f").unwrap();
    for (pools, thr) in [
        (vec![(PoolKind::Avg, 2), (PoolKind::Avg, 2)], 2926),
        (vec![(PoolKind::Avg, 4)], 2926),
        (vec![(PoolKind::Sum, 2), (PoolKind::Avg, 2)], 731),
    ] {
        let net = two_layer(&pools);
        let p = map::map(&chip, &net, &MapOptions::default());
        assert!(p.ok, "{pools:?}: {:?}", p.violations);
        assert_eq!(placed(&p), vec![(1, 64, 0, vec![0]), (2, 8, 0, vec![1])]);
        let hw = HwNet::build(&chip, &net).unwrap();
        let pool = hw.layers[0].pool.as_ref().unwrap();
        assert_eq!((pool.kernel, pool.stride), ([4, 4], [4, 4]), "{pools:?}");
        assert_eq!(hw.layers[1].in_shape, Shape::new(1, 2, 2));
        assert_eq!(hw.layers[0].weight, vec![127]);
        assert_eq!(hw.layers[1].weight, vec![55, -128], "{pools:?}");
        let HwNeuron::If(q) = hw.layers[1].neuron else {
            panic!("not IF")
        };
        assert_eq!((q.threshold, q.min_v), (thr, -thr), "{pools:?}");
    }
}

#[test]
fn pooling_rules_apply_to_the_merged_pooling() {
    let net = |pools: &str| {
        format!(
            "{HEAD}[input]\nshape = [1, 64, 64]\n\
             [[layer]]\nname = \"c1\"\nkind = \"conv2d\"\nout_channels = 4\nkernel = 3\nbias = true\n\
             neuron = {{ kind = \"multi_spike_if\", threshold = 1.0, min_v = -1.0 }}\n{pools}\
             [[layer]]\nname = \"c2\"\nkind = \"conv2d\"\nout_channels = 4\nkernel = 3\nbias = true\n\
             neuron = {{ kind = \"multi_spike_if\", threshold = 1.0, min_v = -1.0 }}\n"
        )
    };
    // SumPool2d((2, 1)) then SumPool2d((1, 2)): sinabs accepts a square 2x2 pooling; core 0
    // kernel 64 / neuron 16384 / bias 4 (the 62x62 map), core 1 256 / 4096 / 4 (31 -> 29).
    let p = map_toml(
        "merged-square",
        &net(
            "[[layer]]\nname = \"pa\"\nkind = \"sum_pool\"\nsize = [2, 1]\n\
              [[layer]]\nname = \"pb\"\nkind = \"sum_pool\"\nsize = [1, 2]\n",
        ),
        InputSource::Host,
    );
    assert!(p.ok, "{:?}", p.violations);
    assert_eq!(
        placed(&p),
        vec![(64, 16384, 4, vec![0]), (256, 4096, 4, vec![1])]
    );
    // SumPool2d(2) then SumPool2d(4): sinabs merges them into pooling [[8, 8]] (which it does
    // not check further); the documented sizes are 1, 2, 4, so it is the merged 8 that breaks
    // the rule, not either pooling alone.
    let p = map_toml(
        "merged-8",
        &net("[[layer]]\nname = \"pa\"\nkind = \"sum_pool\"\nsize = 2\n\
              [[layer]]\nname = \"pb\"\nkind = \"sum_pool\"\nsize = 4\n"),
        InputSource::Host,
    );
    assert_eq!(constraints(&p), vec!["pool_size"]);
    assert_eq!(p.violations[0].needed, Some(8.0));
    // sinabs's memory for it: 64 / 16384 / 4 and, reading 4x7x7, 256 / 256 / 4.
    assert_eq!(
        placed(&p),
        vec![(64, 16384, 4, vec![0]), (256, 256, 4, vec![1])]
    );
    assert!(p.violations[0].message.contains("`pa`, `pb`"));
    // The same product in one layer, and 2 then 2 (= 4): each as sinabs's single pooling.
    let p = map_toml(
        "merged-4",
        &net("[[layer]]\nname = \"pa\"\nkind = \"avg_pool\"\nsize = 2\n\
              [[layer]]\nname = \"pb\"\nkind = \"avg_pool\"\nsize = 2\n"),
        InputSource::Host,
    );
    assert!(p.ok, "{:?}", p.violations);
    // sinabs: layer 1 reads 4x15x15 -> kernel 256, neuron 4 * 2^(4+4) = 1024.
    assert_eq!(
        placed(&p),
        vec![(64, 16384, 4, vec![0]), (256, 1024, 4, vec![1])]
    );
}

#[test]
fn dvs_input_pooling_runs_on_the_dvs_layer() {
    let net = |c: usize, pools: &str| {
        format!(
            "{HEAD}[input]\nshape = [{c}, 64, 64]\n{pools}\
             [[layer]]\nname = \"c1\"\nkind = \"conv2d\"\nout_channels = 4\nkernel = 3\nbias = true\n\
             neuron = {{ kind = \"multi_spike_if\", threshold = 1.0, min_v = -1.0 }}\n"
        )
    };
    let sum2 = "[[layer]]\nname = \"p0\"\nkind = \"sum_pool\"\nsize = 2\n";
    // sinabs, dvs_input=True: `SumPool2d(2) -> Conv2d(2, 4, 3) -> IAFSqueeze` on 2x64x64 is
    // accepted, the pooling on the DVS layer, the conv on core 0 with kernel 128, neuron
    // 4096 (30x30), bias 4.
    let p = map_toml("dvs-2ch-pool", &net(2, sum2), InputSource::Dvs);
    assert!(p.ok, "{:?}", p.violations);
    assert_eq!(placed(&p), vec![(128, 4096, 4, vec![0])]);
    assert!(p.notes.iter().any(|n| n.contains("DVS layer")));
    // The engine runs it from the DVS (the pooled 2x32x32 map is what core 0 reads), and
    // refuses it from the host, as the mapper does.
    let dir = tempdir("dvs-2ch-pool-run");
    let net2 = model::load(&write(&dir, "m.toml", &net(2, sum2))).unwrap();
    let speck = chip::load("speck2f").unwrap();
    let hw = HwNet::build_for(&speck, &net2, InputSource::Dvs).unwrap();
    assert_eq!(hw.layers[0].in_shape, Shape::new(2, 32, 32));
    let err = HwNet::build(&speck, &net2).unwrap_err().to_string();
    assert!(
        err.contains("pools the network input") && err.contains("--input-source dvs"),
        "{err}"
    );
    // From the host the pooling has no core: sinabs refuses it (InvalidGraphStructure,
    // "Pooling layers have to be preceded by a spiking layer"), as we do.
    let p = map_toml("host-2ch-pool", &net(2, sum2), InputSource::Host);
    assert_eq!(constraints(&p), vec!["unsupported_layer"]);
    // 3 channels from the DVS: refused, "A DVSLayer istance can have a max feature dimension
    // of 2 but 3 was given", though no weight layer reads the input directly.
    let p = map_toml("dvs-3ch-pool", &net(3, sum2), InputSource::Dvs);
    assert_eq!(constraints(&p), vec!["input_channels"]);
    assert_eq!(
        (p.violations[0].needed, p.violations[0].limit),
        (Some(3.0), Some(2.0))
    );
    // A pooling whose stride is not its size is refused on the DVS layer as on a core
    // (sinabs: "Stride length 1 should be the same as pooling kernel size 2").
    let p = map_toml(
        "dvs-pool-stride",
        &net(
            2,
            "[[layer]]\nname = \"p0\"\nkind = \"sum_pool\"\nsize = 2\nstride = 1\n",
        ),
        InputSource::Dvs,
    );
    assert_eq!(constraints(&p), vec!["pool_stride"]);
    // The DVS layer pools x and y apart: SumPool2d((2, 1)) is accepted (sinabs: DVS pooling
    // (2, 1), the conv reading 2x32x64, kernel 128, neuron 4 * 2^(5+6) = 8192, bias 4) ...
    let p = map_toml(
        "dvs-pool-2x1",
        &net(
            2,
            "[[layer]]\nname = \"p0\"\nkind = \"sum_pool\"\nsize = [2, 1]\n",
        ),
        InputSource::Dvs,
    );
    assert!(p.ok, "{:?}", p.violations);
    assert_eq!(placed(&p), vec![(128, 8192, 4, vec![0])]);
    // ... but it takes one pooling layer: SumPool2d(2) then SumPool2d(4) in front of the
    // first conv is refused ("Pooling layers {0} could not be assigned to a DynapCNN layer").
    let p = map_toml(
        "dvs-two-pools",
        &net(
            2,
            "[[layer]]\nname = \"p0\"\nkind = \"sum_pool\"\nsize = 2\n\
             [[layer]]\nname = \"p1\"\nkind = \"sum_pool\"\nsize = 4\n",
        ),
        InputSource::Dvs,
    );
    assert_eq!(constraints(&p), vec!["unsupported_layer"]);
}

/// `pooling` (if any) in front of conv 2->4 3x3, then conv 4->2 3x3, both multi-spike IF, on
/// the DVS-sized input `input`; weights drawn uniform in -0.5..1.0 (the same draws whatever
/// the pooling, which has no weights), the first conv's scaled by `w1_factor`.
fn dvs_net(input: Shape, pooling: Option<model::Pool>, w1_factor: f32) -> Network {
    use crate::nets::network;
    use rand::RngExt;
    let mut layers = Vec::new();
    if let Some(p) = pooling {
        layers.push(layer("p0", model::Op::Pool(p), model::Neuron::None));
    }
    let first = layers.len();
    layers.push(layer(
        "c1",
        conv(4, 3, 1, Padding::Explicit([0, 0])),
        msif(1.0),
    ));
    layers.push(layer(
        "c2",
        conv(2, 3, 1, Padding::Explicit([0, 0])),
        msif(1.0),
    ));
    let mut net = network("dvs-pool", input, layers, 7, |_, r| {
        r.random_range(-0.5..1.0)
    });
    for w in &mut net.layers[first].weight.as_mut().unwrap().data {
        *w *= w1_factor;
    }
    net
}

fn pool_of(kind: PoolKind, k: [usize; 2]) -> model::Pool {
    model::Pool {
        kind,
        kernel: k,
        stride: k,
        padding: Padding::Explicit([0, 0]),
    }
}

#[test]
fn dvs_layer_pooling_equals_the_pre_pooled_events() {
    use neurochip::dense;
    use neurochip::engine::{DynapRule, Engine, Frame, RunOptions};
    use neurochip::experiment::layout_of;
    use rand::{RngExt, SeedableRng};
    let chip = chip::load("speck2f").unwrap();
    // 2x17x23 pooled (2, 4): 2x8x5; row 16 and columns 20..23 fall past the pooled map and
    // are dropped, as the DVS layer's cut drops them.
    let raw = Shape::new(2, 17, 23);
    let k = [2, 4];
    let pooled = Shape::new(2, 8, 5);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let data: Vec<u32> = (0..raw.len())
        .map(|_| {
            if rng.random_bool(0.3) {
                rng.random_range(1..4)
            } else {
                0
            }
        })
        .collect();
    // The pre-pooled events, by hand: each event at (x, y, p) to (x / 4, y / 2, p).
    let mut by_hand = vec![0u32; pooled.len()];
    for c in 0..raw.c {
        for y in 0..raw.h {
            for x in 0..raw.w {
                let (py, px) = (y / k[0], x / k[1]);
                if py < pooled.h && px < pooled.w {
                    by_hand[(c * pooled.h + py) * pooled.w + px] +=
                        data[(c * raw.h + y) * raw.w + x];
                }
            }
        }
    }
    let dropped: u32 = data.iter().sum::<u32>() - by_hand.iter().sum::<u32>();
    assert!(
        dropped > 0,
        "the cut must drop something for the test to see it"
    );
    let raw_frame = Frame::new(raw, data).unwrap();
    let pooled_frame = Frame::new(pooled, by_hand).unwrap();
    for rule in [DynapRule::Chip, DynapRule::Sinabs] {
        let opts = RunOptions {
            steps: 4,
            dynapcnn_rule: rule,
            input_source: InputSource::Dvs,
            ..RunOptions::default()
        };
        // Sum pooling: the weights as they are. Average pooling: sinabs scales the first
        // conv's weights by 1 / (2 * 4) before discretising (`consolidate_dvs_pooling`).
        for (kind, factor) in [
            (PoolKind::Sum, 1.0f32),
            (PoolKind::Avg, (1.0f64 / 8.0) as f32),
        ] {
            let with = dvs_net(raw, Some(pool_of(kind, k)), 1.0);
            let without = dvs_net(pooled, None, factor);
            // `map` places it (the pooling on the DVS layer) and `run` runs that placement.
            let mo = MapOptions {
                input_source: InputSource::Dvs,
                ..MapOptions::default()
            };
            let p = map::map(&chip, &with, &mo);
            assert!(p.ok, "{kind:?}: {:?}", p.violations);
            let eng =
                Engine::new(&chip, &with, &layout_of(&chip, &with, &p).unwrap(), &opts).unwrap();
            let q = map::map(&chip, &without, &mo);
            let reference = Engine::new(
                &chip,
                &without,
                &layout_of(&chip, &without, &q).unwrap(),
                &opts,
            )
            .unwrap();
            assert_eq!(eng.hw().layers[0].weight, reference.hw().layers[0].weight);
            assert_eq!(eng.hw().layers[0].neuron, reference.hw().layers[0].neuron);
            let got = eng.simulate(&raw_frame, true).unwrap();
            let want = reference.simulate(&pooled_frame, true).unwrap();
            assert_eq!(got.stats, want.stats, "{rule:?} {kind:?}");
            assert_eq!(got.traces, want.traces, "{rule:?} {kind:?}");
            assert!(
                got.traces.last().unwrap().spikes.iter().any(|&s| s > 0),
                "{kind:?}: no output activity"
            );
            // The dense reference pools the same way.
            let d = dense::run(eng.hw(), &raw_frame, 4).unwrap();
            let dw = dense::run(reference.hw(), &pooled_frame, 4).unwrap();
            assert_eq!(d, dw, "{kind:?}");
            // A frame of the pooled size is not what this network reads.
            assert!(eng.simulate(&pooled_frame, false).is_err());
        }
    }
}

#[test]
fn dvs_layer_average_pooling_scales_the_first_conv_as_sinabs_does() {
    // sinabs 3.1.3, dvs_input=True: AvgPool2d(4) -> Conv2d(1, 2, 1) [0.3, -0.7] ->
    // IAFSqueeze(min_v_mem=-1) on 1x8x8: DVSLayer pool (4, 4), weights [55, -128], threshold
    // 2926, min_v -2926 (the 1/16 in the weights, as for a pooling between layers); with
    // SumPool2d(4): weights [55, -128], threshold 183.
    let chip = chip::load("speck2f").unwrap();
    for (kind, thr) in [(PoolKind::Avg, 2926), (PoolKind::Sum, 183)] {
        let mut layers = vec![
            layer(
                "p0",
                model::Op::Pool(pool_of(kind, [4, 4])),
                model::Neuron::None,
            ),
            layer("c1", conv(2, 1, 1, Padding::Explicit([0, 0])), msif(1.0)),
        ];
        layers[1].inputs = vec![0];
        let input = Shape::new(1, 8, 8);
        infer_shapes(&PathBuf::from("hand"), input, &mut layers).unwrap();
        layers[1].weight = Some(Tensor {
            shape: vec![2, 1, 1, 1],
            data: vec![0.3, -0.7],
        });
        let net = Network {
            name: "hand".into(),
            source: PathBuf::from("hand.toml"),
            input,
            input_spec: Default::default(),
            layers,
            seed: None,
            readout: Default::default(),
        };
        let hw = HwNet::build_for(&chip, &net, InputSource::Dvs).unwrap();
        assert_eq!(hw.layers[0].in_shape, Shape::new(1, 2, 2));
        assert_eq!(hw.layers[0].weight, vec![55, -128], "{kind:?}");
        let HwNeuron::If(q) = hw.layers[0].neuron else {
            panic!("not IF")
        };
        assert_eq!((q.threshold, q.min_v), (thr, -thr), "{kind:?}");
    }
}

#[test]
fn map_and_run_agree_on_dvs_layer_poolings() {
    let net = |pools: &str| {
        format!(
            "{HEAD}[input]\nshape = [2, 32, 32]\n{pools}\
             [[layer]]\nname = \"c1\"\nkind = \"conv2d\"\nout_channels = 4\nkernel = 3\nbias = true\n\
             neuron = {{ kind = \"multi_spike_if\", threshold = 1.0, min_v = -1.0 }}\n"
        )
    };
    let pool = |kind: &str, extra: &str| {
        format!("[[layer]]\nname = \"p0\"\nkind = \"{kind}\"\nsize = 2\n{extra}")
    };
    let speck = chip::load("speck2f").unwrap();
    // (pooling, DVS accepted, what `map` and the engine name for a refusal)
    let cases = [
        (pool("sum_pool", ""), true, ""),
        (pool("avg_pool", ""), true, ""),
        (pool("sum_pool", "stride = 1\n"), false, "stride"),
        (pool("avg_pool", "padding = 1\n"), false, "padding"),
        (
            format!(
                "{}[[layer]]\nname = \"p1\"\nkind = \"sum_pool\"\nsize = 2\n",
                pool("sum_pool", "")
            ),
            false,
            "",
        ),
    ];
    for (i, (pools, dvs_ok, why)) in cases.iter().enumerate() {
        let dir = tempdir(&format!("dvs-agree-{i}"));
        let m = model::load(&write(&dir, "m.toml", &net(pools))).unwrap();
        for source in [InputSource::Dvs, InputSource::Host] {
            let p = map::map(
                &speck,
                &m,
                &MapOptions {
                    input_source: source,
                    ..MapOptions::default()
                },
            );
            let hw = HwNet::build_for(&speck, &m, source);
            let want = *dvs_ok && source == InputSource::Dvs;
            assert_eq!(p.ok, want, "case {i} {source:?}: {:?}", p.violations);
            assert_eq!(hw.is_ok(), want, "case {i} {source:?}: {:?}", hw.err());
            if !want && source == InputSource::Dvs && !why.is_empty() {
                assert!(
                    p.violations.iter().any(|v| v.constraint.contains(why)),
                    "case {i}: {:?}",
                    p.violations
                );
                let err = hw.unwrap_err().to_string();
                assert!(err.contains(why) && err.contains("`p0`"), "case {i}: {err}");
            }
        }
    }
}

#[test]
fn a_weight_layer_without_a_spiking_layer_is_refused() {
    // sinabs: Conv2d -> Conv2d (no IAFSqueeze between) raises InvalidEdge "... can not
    // target ..."; here the first layer's `none` neuron is the violation.
    let text = format!(
        "{HEAD}[input]\nshape = [1, 16, 16]\n\
         [[layer]]\nname = \"c1\"\nkind = \"conv2d\"\nout_channels = 4\nkernel = 3\n\
         neuron = {{ kind = \"none\" }}\n\
         [[layer]]\nname = \"c2\"\nkind = \"conv2d\"\nout_channels = 4\nkernel = 3\n\
         neuron = {{ kind = \"multi_spike_if\", threshold = 1.0, min_v = -1.0 }}\n"
    );
    let p = map_toml("no-neuron", &text, InputSource::Host);
    assert_eq!(constraints(&p), vec!["unsupported_neuron"]);
    assert_eq!(p.violations[0].layer.as_deref(), Some("c1"));
}

#[test]
fn max_flow_places_probe_networks_where_sinabs_does() {
    let iaf = "neuron = { kind = \"multi_spike_if\", threshold = 1.0, min_v = -1.0 }\n";
    // Probe network 253: 2x16x16 -> conv 128 9x9 s2 + bias -> sum 2 -> conv 17 3x3 p1 + bias
    // -> sum 2 -> conv 1 1x1 -> flatten -> linear 1000. sinabs: cores [3, 5, 0, 1], memory
    // (32768, 2048, 128), (65536, 68, 17), (17, 1, 0), (1024, 1000, 0).
    let text = format!(
        "{HEAD}[input]\nshape = [2, 16, 16]\n\
         [[layer]]\nname = \"w0\"\nkind = \"conv2d\"\nout_channels = 128\nkernel = 9\nstride = 2\nbias = true\n{iaf}\
         [[layer]]\nname = \"p0\"\nkind = \"sum_pool\"\nsize = 2\n\
         [[layer]]\nname = \"w1\"\nkind = \"conv2d\"\nout_channels = 17\nkernel = 3\npadding = 1\nbias = true\n{iaf}\
         [[layer]]\nname = \"p1\"\nkind = \"sum_pool\"\nsize = 2\n\
         [[layer]]\nname = \"w2\"\nkind = \"conv2d\"\nout_channels = 1\nkernel = 1\n{iaf}\
         [[layer]]\nname = \"flat\"\nkind = \"flatten\"\n\
         [[layer]]\nname = \"w3\"\nkind = \"linear\"\nout_features = 1000\n{iaf}"
    );
    let p = map_toml("probe253", &text, InputSource::Host);
    assert!(p.ok, "{:?}", p.violations);
    assert_eq!(
        placed(&p),
        vec![
            (32768, 2048, 128, vec![3]),
            (65536, 68, 17, vec![5]),
            (17, 1, 0, vec![0]),
            (1024, 1000, 0, vec![1]),
        ]
    );
    // Probe network 279 (clean set): 2x64x64 -> conv 15 7x7 s8 p1 -> avg 4 -> conv 256 1x1 +
    // bias -> flatten -> linear 64 -> linear 2 + bias -> linear 128. sinabs: cores
    // [0, 1, 5, 2, 3], memory (2048, 960, 0), (3840, 1024, 256), (65536, 64, 0),
    // (128, 2, 2), (256, 128, 0).
    let text = format!(
        "{HEAD}[input]\nshape = [2, 64, 64]\n\
         [[layer]]\nname = \"w0\"\nkind = \"conv2d\"\nout_channels = 15\nkernel = 7\nstride = 8\npadding = 1\n{iaf}\
         [[layer]]\nname = \"p0\"\nkind = \"avg_pool\"\nsize = 4\n\
         [[layer]]\nname = \"w1\"\nkind = \"conv2d\"\nout_channels = 256\nkernel = 1\nbias = true\n{iaf}\
         [[layer]]\nname = \"flat\"\nkind = \"flatten\"\n\
         [[layer]]\nname = \"w2\"\nkind = \"linear\"\nout_features = 64\n{iaf}\
         [[layer]]\nname = \"w3\"\nkind = \"linear\"\nout_features = 2\nbias = true\n{iaf}\
         [[layer]]\nname = \"w4\"\nkind = \"linear\"\nout_features = 128\n{iaf}"
    );
    let p = map_toml("probe279", &text, InputSource::Host);
    assert!(p.ok, "{:?}", p.violations);
    assert_eq!(
        placed(&p),
        vec![
            (2048, 960, 0, vec![0]),
            (3840, 1024, 256, vec![1]),
            (65536, 64, 0, vec![5]),
            (128, 2, 2, vec![2]),
            (256, 128, 0, vec![3]),
        ]
    );
}
