//! Property tests of constraint enforcement. The checker here is written independently of
//! the mapper (brute-force enumeration, `next_power_of_two` instead of log2 arithmetic):
//! every accepted placement must satisfy every limit it checks; lowering one limit just
//! below what a mapped network needs must turn the result into a rejection naming exactly
//! that constraint; and the mapper never panics.

use std::collections::{BTreeMap, BTreeSet};

use neurochip::chip::{self, ChipSpec, Family, NpType};
use neurochip::map::{self, AkidaMode, MapOptions, Placement};
use neurochip::model::{
    self, Conv2d, Layer, Linear, Network, Neuron, Op, Padding, Pool, PoolKind, Quant, Reset, Shape,
};
use proptest::prelude::*;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Flavour {
    Dynapcnn,
    Akida,
    Loihi,
}

#[derive(Debug, Clone)]
struct ConvSpec {
    out: usize,
    k: usize,
    stride: usize,
    pad: usize,
    pool: bool,
}

#[derive(Debug, Clone)]
struct NetSpec {
    c: usize,
    h: usize,
    w: usize,
    convs: Vec<ConvSpec>,
    fcs: Vec<usize>,
    seed: u64,
}

fn conv_spec() -> impl Strategy<Value = ConvSpec> {
    (1usize..12, 1usize..6, 1usize..3, 0usize..3, any::<bool>()).prop_map(
        |(out, k, stride, pad, pool)| ConvSpec {
            out,
            k,
            stride,
            pad,
            pool,
        },
    )
}

fn net_spec() -> impl Strategy<Value = NetSpec> {
    (
        1usize..3,
        6usize..40,
        6usize..40,
        prop::collection::vec(conv_spec(), 0..4),
        prop::collection::vec(1usize..48, 1..3),
        any::<u64>(),
    )
        .prop_map(|(c, h, w, convs, fcs, seed)| NetSpec {
            c,
            h,
            w,
            convs,
            fcs,
            seed,
        })
}

fn neuron(f: Flavour, last: bool) -> Neuron {
    match f {
        Flavour::Dynapcnn => Neuron::If {
            threshold: 1.0,
            reset: Reset::Subtract,
            min_v: Some(-1.0),
            multi_spike: true,
        },
        Flavour::Loihi => Neuron::Lif {
            du: 4095,
            dv: 205,
            vth: 16,
            bias_mant: 0,
            bias_exp: 0,
        },
        Flavour::Akida if last => Neuron::None,
        Flavour::Akida => Neuron::Akida {
            act_bits: 4,
            act_step: 1.0,
            threshold: 0.0,
        },
    }
}

fn layer(name: String, op: Op, neuron: Neuron, inputs: Vec<usize>, bits: u32) -> Layer {
    let s = Shape::new(1, 1, 1);
    Layer {
        name,
        op,
        neuron,
        quant: Some(Quant {
            weight_bits: bits,
            signed: true,
            weight_exp: 0,
        }),
        inputs,
        in_shape: s,
        out_shape: s,
        weight: None,
        bias: None,
        channel: Default::default(),
        drawn: false,
    }
}

/// Builds the network the spec describes for a family, dropping layers whose shapes would
/// not chain (the property concerns constraints, not shape errors).
fn build(spec: &NetSpec, f: Flavour) -> Network {
    let (c, h, w) = match f {
        Flavour::Akida => (1, spec.h.max(8), spec.w.max(8)),
        Flavour::Dynapcnn => (spec.c, spec.h, spec.h),
        Flavour::Loihi => (spec.c, spec.h, spec.w),
    };
    let input = Shape::new(c, h, w);
    let mut layers: Vec<Layer> = Vec::new();
    let mut shape = input;
    for (i, cs) in spec.convs.iter().enumerate() {
        let (k, stride, padding, bits) = match f {
            Flavour::Akida if i == 0 => ([3, 5, 7][cs.k % 3], cs.stride, Padding::Same, 8),
            Flavour::Akida => ([1, 3, 5][cs.k % 3], 1, Padding::Same, 4),
            _ => (cs.k, cs.stride, Padding::Explicit([cs.pad, cs.pad]), 8),
        };
        let op = Op::Conv2d(Conv2d {
            out_channels: cs.out,
            kernel: [k, k],
            stride: [stride, stride],
            padding,
            dilation: [1, 1],
            groups: 1,
            bias: i % 2 == 1,
        });
        let Ok(out) = model::infer_shape(&op, shape) else {
            continue;
        };
        let inputs = if layers.is_empty() {
            vec![]
        } else {
            vec![layers.len() - 1]
        };
        layers.push(layer(
            format!("conv{i}"),
            op,
            neuron(f, false),
            inputs,
            bits,
        ));
        shape = out;
        let pool = match f {
            Flavour::Dynapcnn if cs.pool => Some(PoolKind::Sum),
            Flavour::Akida if cs.pool && layers.len() == 1 => Some(PoolKind::Max),
            _ => None,
        };
        if let Some(kind) = pool {
            let op = Op::Pool(Pool {
                kind,
                kernel: [2, 2],
                stride: [2, 2],
                padding: Padding::Explicit([0, 0]),
            });
            if let Ok(out) = model::infer_shape(&op, shape) {
                layers.push(layer(
                    format!("pool{i}"),
                    op,
                    Neuron::None,
                    vec![layers.len() - 1],
                    8,
                ));
                shape = out;
            }
        }
    }
    if f == Flavour::Dynapcnn && shape.h != shape.w {
        // A linear layer after a non-square map is a non-square kernel on DynapCNN.
        layers.clear();
    }
    if !layers.is_empty() {
        layers.push(layer(
            "flatten".into(),
            Op::Flatten,
            Neuron::None,
            vec![layers.len() - 1],
            8,
        ));
    }
    for (i, &out) in spec.fcs.iter().enumerate() {
        let inputs = if layers.is_empty() {
            vec![]
        } else {
            vec![layers.len() - 1]
        };
        let last = i + 1 == spec.fcs.len();
        let bits = if f == Flavour::Akida { 4 } else { 8 };
        layers.push(layer(
            format!("fc{i}"),
            Op::Linear(Linear {
                out_features: out,
                bias: false,
            }),
            neuron(f, last),
            inputs,
            bits,
        ));
    }
    let path = std::path::Path::new("generated.toml");
    model::infer_shapes(path, input, &mut layers).expect("generated shapes chain");
    model::weights::attach(path, None, Some(spec.seed), &mut layers).unwrap();
    Network {
        name: "generated".into(),
        source: path.into(),
        input,
        input_spec: Default::default(),
        layers,
        seed: Some(spec.seed),
        readout: Default::default(),
    }
}

fn shipped(name: &str) -> ChipSpec {
    chip::load(name).unwrap()
}

// ---------------------------------------------------------------- independent checker

/// The input shape of a layer before any flatten in front of it.
fn unflattened_input(net: &Network, i: usize) -> Shape {
    let l = &net.layers[i];
    match l.inputs.first() {
        Some(&j) if matches!(net.layers[j].op, Op::Flatten) => unflattened_input(net, j),
        _ => l.in_shape,
    }
}

fn weight_layers(net: &Network) -> Vec<usize> {
    (0..net.layers.len())
        .filter(|&i| net.layers[i].has_weights())
        .collect()
}

fn check_dynapcnn(chip: &ChipSpec, net: &Network, p: &Placement) -> Result<(), String> {
    let Family::Dynapcnn(d) = &chip.family else {
        unreachable!()
    };
    let placed: Vec<_> = p
        .layers
        .iter()
        .filter(|l| l.kind == "conv2d" || l.kind == "linear")
        .collect();
    let wl = weight_layers(net);
    if placed.len() != wl.len() {
        return Err("every weight layer must be placed".into());
    }
    let mut used = BTreeSet::new();
    for (gp, &w) in placed.iter().zip(&wl) {
        if gp.cores.len() != 1 || !used.insert(gp.cores[0]) {
            return Err(format!(
                "layer {} must own exactly one core of its own: {:?}",
                gp.name, gp.cores
            ));
        }
        let core = d
            .cores
            .iter()
            .find(|c| c.id == gp.cores[0])
            .ok_or("no such core")?;
        let l = &net.layers[w];
        let (c_in, kh, kw, f, oh, ow, bias) = match &l.op {
            Op::Conv2d(c) => (
                l.in_shape.c,
                c.kernel[0],
                c.kernel[1],
                c.out_channels,
                l.out_shape.h,
                l.out_shape.w,
                c.bias,
            ),
            Op::Linear(lin) => {
                let s = unflattened_input(net, w);
                (s.c, s.h, s.w, lin.out_features, 1, 1, lin.bias)
            }
            _ => unreachable!(),
        };
        let kernel =
            c_in as u64 * ((kh * kw) as u64).next_power_of_two() * (f as u64).next_power_of_two();
        let neuron = f as u64 * (oh as u64).next_power_of_two() * (ow as u64).next_power_of_two();
        let b = if bias { f as u64 } else { 0 };
        if kernel > core.kernel_memory_words
            || neuron > core.neuron_memory_words
            || b > core.bias_memory_words
        {
            return Err(format!(
                "layer {} ({kernel}, {neuron}, {b}) does not fit core {}",
                gp.name, core.id
            ));
        }
        if kh.max(kw) > d.max_kernel || kh != kw {
            return Err(format!("kernel {kh}x{kw}"));
        }
        if c_in > d.max_channels || f > d.max_channels {
            return Err("channels".into());
        }
        if oh > d.max_output_hw[0] || ow > d.max_output_hw[1] {
            return Err("output size".into());
        }
        if let Op::Conv2d(c) = &l.op {
            if !d.strides.contains(&c.stride[0]) || !d.strides.contains(&c.stride[1]) {
                return Err("stride".into());
            }
        }
        if l.inputs.is_empty()
            && (l.in_shape.h > d.max_input_hw[0]
                || l.in_shape.w > d.max_input_hw[1]
                || (p.input_source == Some(map::InputSource::Dvs)
                    && l.in_shape.c > d.max_input_channels))
        {
            return Err("input".into());
        }
    }
    if used.len() > d.cores.len() {
        return Err("more layers than cores".into());
    }
    Ok(())
}

/// Synapse-block words and distinct axons of the outputs `outs` of layer `l`, counted by
/// enumerating every synapse.
fn loihi_core_need(lo: &chip::Loihi, l: &Layer, outs: std::ops::Range<usize>) -> (u64, usize) {
    let mut per_axon: BTreeMap<usize, u64> = BTreeMap::new();
    for o in outs {
        for i in inputs_of(l, o) {
            *per_axon.entry(i).or_default() += 1;
        }
    }
    let wb = l.quant.unwrap().weight_bits as u64;
    let bits = wb
        + lo.delay_bits
        + lo.tag_bits
        + if matches!(l.op, Op::Conv2d(_)) {
            lo.index_bits
        } else {
            0
        };
    let words = per_axon
        .values()
        .map(|&n| (n * bits + lo.block_header_bits).div_ceil(lo.synapse_word_bits))
        .sum();
    (words, per_axon.len())
}

fn inputs_of(l: &Layer, o: usize) -> Vec<usize> {
    match &l.op {
        Op::Linear(_) => (0..l.in_shape.len()).collect(),
        Op::Conv2d(c) => {
            let (s, i) = (l.out_shape, l.in_shape);
            let co = o / (s.h * s.w);
            let yo = (o / s.w) % s.h;
            let xo = o % s.w;
            let Padding::Explicit([ph, pw]) = c.padding else {
                panic!("explicit padding only here")
            };
            let mut v = Vec::new();
            let _ = co;
            for ci in 0..i.c {
                for ky in 0..c.kernel[0] {
                    for kx in 0..c.kernel[1] {
                        let y = (yo * c.stride[0] + ky) as i64 - ph as i64;
                        let x = (xo * c.stride[1] + kx) as i64 - pw as i64;
                        if y >= 0 && x >= 0 && (y as usize) < i.h && (x as usize) < i.w {
                            v.push((ci * i.h + y as usize) * i.w + x as usize);
                        }
                    }
                }
            }
            v
        }
        _ => vec![],
    }
}

/// For each placed weight layer: (model layer, neurons per core, core ids).
fn loihi_layout(net: &Network, p: &Placement) -> Vec<(usize, usize, Vec<usize>)> {
    p.layers
        .iter()
        .filter(|g| !g.cores.is_empty())
        .map(|g| {
            (
                net.index_of(&g.name).unwrap(),
                g.neurons_per_core,
                g.cores.clone(),
            )
        })
        .collect()
}

/// Output axons needed by each neuron of `src`: distinct destination cores it reaches.
fn reach(net: &Network, layout: &[(usize, usize, Vec<usize>)], src_pos: usize) -> Vec<u64> {
    let n = net.layers[layout[src_pos].0].out_shape.len();
    let mut dests: Vec<BTreeSet<usize>> = vec![BTreeSet::new(); n];
    if let Some((dst, s, _)) = layout.get(src_pos + 1) {
        let l = &net.layers[*dst];
        for o in 0..l.out_shape.len() {
            for i in inputs_of(l, o) {
                dests[i].insert(o / s);
            }
        }
    }
    dests.iter().map(|d| d.len() as u64).collect()
}

fn check_loihi(chip: &ChipSpec, net: &Network, p: &Placement) -> Result<(), String> {
    let Family::Loihi(lo) = &chip.family else {
        unreachable!()
    };
    let layout = loihi_layout(net, p);
    if layout.len() != weight_layers(net).len() {
        return Err("every weight layer must be placed".into());
    }
    let mut all = BTreeSet::new();
    for (pos, (w, s, cores)) in layout.iter().enumerate() {
        let l = &net.layers[*w];
        let n = l.out_shape.len();
        if *s == 0 || *s > lo.neurons_per_core || cores.len() != n.div_ceil(*s) {
            return Err(format!(
                "{}: {s} neurons per core over {} cores",
                l.name,
                cores.len()
            ));
        }
        let r = reach(net, &layout, pos);
        for (ci, start) in (0..n).step_by(*s).enumerate() {
            let (words, axons) = loihi_core_need(lo, l, start..(start + s).min(n));
            if words > lo.synapse_memory_words || axons > lo.input_axons {
                return Err(format!(
                    "{} core {ci}: {words} words, {axons} axons",
                    l.name
                ));
            }
            let out: u64 = r[start..(start + s).min(n)].iter().sum();
            if out > lo.output_axons as u64 {
                return Err(format!("{} core {ci}: {out} output axons", l.name));
            }
        }
        for &c in cores {
            if c >= chip.mesh.columns * chip.mesh.rows * chip.mesh.cores_per_node || !all.insert(c)
            {
                return Err(format!("core {c} reused or off the mesh"));
            }
        }
    }
    if all.len() > lo.cores {
        return Err("too many cores".into());
    }
    Ok(())
}

fn check_akida(chip: &ChipSpec, net: &Network, p: &Placement) -> Result<(), String> {
    let Family::Akida(a) = &chip.family else {
        unreachable!()
    };
    let mut used: BTreeSet<(usize, usize, usize)> = BTreeSet::new();
    for (gi, g) in p.layers.iter().enumerate() {
        let i = net.index_of(&g.name).unwrap();
        let l = &net.layers[i];
        match &l.op {
            Op::Conv2d(c) if gi == 0 => {
                if g.np_types != ["hrc"] || !a.hrc_kernels.contains(&c.kernel[0]) {
                    return Err("input conv must run on the HRC".into());
                }
            }
            Op::Conv2d(c) => {
                if g.cores.is_empty()
                    || g.np_types.iter().any(|t| t != "cnp1")
                    || !a.cnp_kernels.contains(&c.kernel[0])
                {
                    return Err(format!("{} must run on CNPs", g.name));
                }
                let filters_per_np = c.out_channels.div_ceil(g.cores.len()).max(1);
                let k = c.kernel[0];
                let wb = l.quant.unwrap().weight_bits as u64;
                // A lower bound on what the vendor engine stores, from what akida 2.19.3
                // reports on the virtual AKD1000 (`mem_info.weight_size`): filters take room
                // in groups of 8 (1 and 8 5x5x3 filters at 4 bits: 300 B; 9: 600 B), each
                // input channel holds its filters' taps in blocks of 100 B at 4 bits (50 B at
                // 1-2 bits) with no more than the taps' own bits (8 5x5 filters at 4 bits,
                // 800 bits, fill one block), and a 7x7 kernel at 4 bits takes 3 blocks for
                // one group (2 channels: 600 B). The NPs share the filters evenly (spatial
                // splits only add NPs), so the busiest holds ceil(filters / NPs) of them.
                let block_bits = if wb >= 4 { 800 } else { 400 };
                let tap_bits = filters_per_np.div_ceil(8) as u64 * 8 * (k * k) as u64 * wb;
                let min_blocks = if k == 7 && wb >= 4 { 3 } else { 1 };
                let units = tap_bits.div_ceil(block_bits).max(min_blocks);
                let bytes = l.in_shape.c as u64 * units * block_bits / 8;
                if filters_per_np > a.cnp_max_filters || bytes > a.np_weight_memory_bytes {
                    return Err(format!(
                        "{}: {filters_per_np} filters in {bytes} B per CNP",
                        g.name
                    ));
                }
            }
            Op::Linear(_) => {
                if g.cores.len() != 1 || l.in_shape.len() > a.fnp_max_inputs {
                    return Err(format!("{} must run on one FNP", g.name));
                }
                let want = if g.np_types[0] == "fnp3" {
                    NpType::Fnp3
                } else {
                    NpType::Fnp2
                };
                if !a.nps[g.cores[0]].types.contains(&want) {
                    return Err(format!("NP {} cannot be {want:?}", g.cores[0]));
                }
            }
            _ => continue,
        }
        let seq = g.sequence.ok_or("no sequence")?;
        // NPs are reprogrammed between passes: one NP per layer within a pass.
        let pass = g.pass.ok_or("no pass")?;
        if pass > 1 && !a.multi_pass {
            return Err(format!(
                "{}: pass {pass} on a chip without multi-pass",
                g.name
            ));
        }
        for &np in &g.cores {
            if np >= a.nps.len() || !used.insert((seq, pass, np)) {
                return Err(format!("NP {np} reused in sequence {seq} pass {pass}"));
            }
        }
    }
    Ok(())
}

/// The proptest counterexample `cc c9ff...` (tests/proptest-regressions/map_props.txt):
/// with 300 B of NP weight SRAM, a 5x5 convolution of 8 filters over 3 channels at 4 bits
/// fits one CNP exactly. akida 2.19.3 on the virtual AKD1000 reports 300 B for it
/// (`mem_info.weight_size`; 1 filter also 300 B, 9 filters 600 B): the checker's old
/// 50/48 word overhead on the taps was wrong there, the mapper right. One byte less and
/// the layer is refused by name.
#[test]
fn five_by_five_filters_fill_a_300_byte_np_exactly() {
    let spec = NetSpec {
        c: 1,
        h: 6,
        w: 6,
        convs: vec![
            ConvSpec {
                out: 3,
                k: 1,
                stride: 1,
                pad: 0,
                pool: false,
            },
            ConvSpec {
                out: 8,
                k: 5,
                stride: 1,
                pad: 0,
                pool: false,
            },
        ],
        fcs: vec![1],
        seed: 0,
    };
    let net = build(&spec, Flavour::Akida);
    let map_with = |mem: u64| {
        let mut chip = shipped("akd1000");
        if let Family::Akida(a) = &mut chip.family {
            a.np_weight_memory_bytes = mem;
        }
        let p = map::map(
            &chip,
            &net,
            &MapOptions {
                akida_mode: AkidaMode::Minimal,
                ..MapOptions::default()
            },
        );
        (chip, p)
    };
    let (chip, p) = map_with(300);
    assert!(p.ok, "{:?}", p.violations);
    let conv1 = p.layers.iter().find(|l| l.name == "conv1").unwrap();
    assert_eq!(conv1.cores.len(), 1);
    assert_eq!(conv1.np_weight_bytes, Some(300));
    assert_eq!(check(&chip, &net, &p), Ok(()));
    let (_, p) = map_with(299);
    assert!(!p.ok);
    assert!(names(&p).contains(&"cnp_weight_memory".to_string()));
}

fn check(chip: &ChipSpec, net: &Network, p: &Placement) -> Result<(), String> {
    match chip.family {
        Family::Dynapcnn(_) => check_dynapcnn(chip, net, p),
        Family::Loihi(_) => check_loihi(chip, net, p),
        Family::Akida(_) => check_akida(chip, net, p),
    }
}

fn names(p: &Placement) -> Vec<String> {
    p.violations.iter().map(|v| v.constraint.clone()).collect()
}

fn mapped(chip: &ChipSpec, net: &Network) -> Placement {
    map::map(chip, net, &MapOptions::default())
}

// ---------------------------------------------------------------- random chips

fn random_dynapcnn(k: [u32; 4], n: [u32; 4]) -> ChipSpec {
    let mut c = shipped("speck2f");
    if let Family::Dynapcnn(d) = &mut c.family {
        for core in d.cores.iter_mut() {
            core.kernel_memory_words = 1 << k[core.id % 4];
            core.neuron_memory_words = 1 << n[core.id % 4];
        }
    }
    c
}

fn random_loihi(npc: usize, words: u64, axons: usize, out: usize) -> ChipSpec {
    let mut c = shipped("loihi");
    if let Family::Loihi(l) = &mut c.family {
        l.neurons_per_core = npc;
        l.synapse_memory_words = words;
        l.input_axons = axons;
        l.output_axons = out;
    }
    c
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    #[test]
    fn accepted_dynapcnn_placements_satisfy_every_limit(spec in net_spec(), k in prop::array::uniform4(6u32..17), n in prop::array::uniform4(6u32..17)) {
        let net = build(&spec, Flavour::Dynapcnn);
        let chip = random_dynapcnn(k, n);
        let p = mapped(&chip, &net);
        if p.ok {
            prop_assert_eq!(check(&chip, &net, &p), Ok(()));
        } else {
            prop_assert!(!p.violations.is_empty());
        }
    }

    #[test]
    fn accepted_loihi_placements_satisfy_every_limit(spec in net_spec(), npc in 8usize..1100, words in 32u64..3000, axons in 300usize..8000, out in 300usize..8000) {
        let net = build(&spec, Flavour::Loihi);
        let chip = random_loihi(npc, words, axons, out);
        let p = mapped(&chip, &net);
        if p.ok {
            prop_assert_eq!(check(&chip, &net, &p), Ok(()));
        } else {
            prop_assert!(!p.violations.is_empty());
        }
    }

    #[test]
    fn accepted_akida_placements_satisfy_every_limit(spec in net_spec(), minimal in any::<bool>(), mem in 100u64..44800) {
        let net = build(&spec, Flavour::Akida);
        let mut chip = shipped(if spec.seed % 2 == 0 { "akd1000" } else { "akd1500" });
        if let Family::Akida(a) = &mut chip.family { a.np_weight_memory_bytes = mem; }
        let mode = if minimal { AkidaMode::Minimal } else { AkidaMode::AllNps };
        let p = map::map(&chip, &net, &MapOptions {
        akida_mode: mode,
        ..MapOptions::default()
    });
        if p.ok {
            prop_assert_eq!(check(&chip, &net, &p), Ok(()));
        } else {
            prop_assert!(!p.violations.is_empty());
        }
    }

    #[test]
    fn lowering_a_dynapcnn_limit_names_it(spec in net_spec()) {
        let net = build(&spec, Flavour::Dynapcnn);
        let base = random_dynapcnn([16; 4], [16; 4]);
        let p = mapped(&base, &net);
        prop_assume!(p.ok);
        let placed: Vec<_> = p.layers.iter().filter(|l| l.kernel_memory.is_some()).collect();
        let max_k = placed.iter().map(|l| l.kernel_memory.unwrap()).max().unwrap();
        let max_n = placed.iter().map(|l| l.neuron_memory.unwrap()).max().unwrap();
        let set = |f: &dyn Fn(&mut chip::Dynapcnn)| {
            let mut c = base.clone();
            if let Family::Dynapcnn(d) = &mut c.family { f(d); }
            names(&mapped(&c, &net))
        };
        prop_assert!(set(&|d| d.cores.iter_mut().for_each(|c| c.kernel_memory_words = max_k - 1)).contains(&"kernel_memory".to_string()));
        prop_assert!(set(&|d| d.cores.iter_mut().for_each(|c| c.neuron_memory_words = max_n - 1)).contains(&"neuron_memory".to_string()));
        let n_layers = placed.len();
        prop_assert!(set(&|d| d.cores.truncate(n_layers - 1)).contains(&"cores".to_string()) || n_layers == 1);
        let max_side = weight_layers(&net).iter().map(|&w| match &net.layers[w].op {
            Op::Conv2d(c) => c.kernel[0],
            _ => unflattened_input(&net, w).h,
        }).max().unwrap();
        if max_side > 1 {
            prop_assert!(set(&|d| d.max_kernel = max_side - 1).contains(&"kernel_size".to_string()));
        }
        let max_ch = weight_layers(&net).iter().map(|&w| {
            let l = &net.layers[w];
            l.out_shape.c.max(unflattened_input(&net, w).c)
        }).max().unwrap();
        if max_ch > 1 {
            prop_assert!(set(&|d| d.max_channels = max_ch - 1).contains(&"channels".to_string()));
        }
        let side = net.input.h.max(net.input.w);
        prop_assert!(set(&|d| d.max_input_hw = [side - 1, side - 1]).contains(&"input_size".to_string()));
    }

    #[test]
    fn lowering_a_loihi_limit_names_it(spec in net_spec()) {
        let net = build(&spec, Flavour::Loihi);
        let base = random_loihi(1024, 16384, 4096, 4096);
        let p = mapped(&base, &net);
        prop_assume!(p.ok);
        let Family::Loihi(lo) = &base.family else { unreachable!() };
        let layout = loihi_layout(&net, &p);
        // What one neuron per core needs at least: the largest single-neuron fan-in and words.
        let (mut min_words, mut min_axons) = (0u64, 0usize);
        for (w, _, _) in &layout {
            let l = &net.layers[*w];
            for o in 0..l.out_shape.len() {
                let (words, axons) = loihi_core_need(lo, l, o..o + 1);
                min_words = min_words.max(words);
                min_axons = min_axons.max(axons);
            }
        }
        let max_reach = (0..layout.len()).flat_map(|i| reach(&net, &layout, i)).max().unwrap();
        let set = |f: &dyn Fn(&mut chip::Loihi)| {
            let mut c = base.clone();
            if let Family::Loihi(l) = &mut c.family { f(l); }
            names(&mapped(&c, &net))
        };
        prop_assert!(set(&|l| l.synapse_memory_words = min_words - 1).contains(&"synapse_memory".to_string()));
        if min_axons > 1 {
            prop_assert!(set(&|l| l.input_axons = min_axons - 1).contains(&"input_axons".to_string()));
        }
        if max_reach > 1 {
            prop_assert!(set(&|l| l.output_axons = max_reach as usize - 1).contains(&"output_axons".to_string()));
        }
        let used = p.resources.cores;
        prop_assert!(set(&|l| l.cores = used - 1).contains(&"cores".to_string()) || used == 1);
    }

    #[test]
    fn lowering_an_akida_limit_names_it(spec in net_spec()) {
        let net = build(&spec, Flavour::Akida);
        let base = shipped("akd1000");
        let p = map::map(&base, &net, &MapOptions {
        akida_mode: AkidaMode::Minimal,
        ..MapOptions::default()
    });
        prop_assume!(p.ok);
        let set = |f: &dyn Fn(&mut chip::Akida)| {
            let mut c = base.clone();
            if let Family::Akida(a) = &mut c.family { f(a); }
            names(&map::map(&c, &net, &MapOptions {
        akida_mode: AkidaMode::Minimal,
        ..MapOptions::default()
    }))
        };
        let fc_in = net.layers.iter().filter(|l| matches!(l.op, Op::Linear(_))).map(|l| l.in_shape.len()).max().unwrap();
        prop_assert!(set(&|a| a.fnp_max_inputs = fc_in - 1).contains(&"fnp_inputs".to_string()));
        // One filter per input channel takes at least one 100-byte unit (three for 7x7).
        let one_filter = net.layers.iter().enumerate().filter(|(i, l)| *i > 0 && matches!(l.op, Op::Conv2d(_))).map(|(_, l)| {
            let Op::Conv2d(c) = &l.op else { unreachable!() };
            l.in_shape.c as u64 * if c.kernel[0] == 7 { 300 } else { 100 }
        }).max();
        if let Some(b) = one_filter {
            prop_assert!(set(&|a| a.np_weight_memory_bytes = b - 1).contains(&"cnp_weight_memory".to_string()));
        }
        if let Op::Conv2d(c) = &net.layers[0].op {
            let (k, f) = (c.kernel[0], c.out_channels);
            if f > 1 {
                prop_assert!(set(&|a| a.hrc_max_filters = vec![(1, k, f - 1)]).contains(&"filters".to_string()));
            }
        }
    }
}

#[test]
fn the_mapper_never_panics_on_odd_networks() {
    // Graph shapes the strategies above do not produce: a lone pooling layer, branching,
    // summed inputs, a linear first layer, a network wider than any chip.
    let text = r#"schema_version = 1
name = "odd"
[input]
shape = [2, 16, 16]
[[layer]]
name = "pool"
kind = "max_pool"
size = 2
[[layer]]
name = "a"
kind = "conv2d"
out_channels = 2000
kernel = 3
padding = 1
[[layer]]
name = "b"
kind = "conv2d"
out_channels = 3
kernel = 3
padding = 1
inputs = ["pool"]
[[layer]]
name = "c"
kind = "conv2d"
out_channels = 3
kernel = 1
inputs = ["a"]
[[layer]]
name = "s"
kind = "linear"
out_features = 5
inputs = ["b", "c"]
"#;
    let d = crate::common::tempdir("odd");
    let p = crate::common::write(&d, "odd.toml", text);
    let net = model::load_toml(&p).unwrap();
    for name in chip::list_shipped() {
        let chip = shipped(&name);
        for mode in [AkidaMode::Minimal, AkidaMode::AllNps] {
            let pl = map::map(
                &chip,
                &net,
                &MapOptions {
                    akida_mode: mode,
                    ..MapOptions::default()
                },
            );
            assert!(!pl.ok, "{name} accepted an unmappable network");
            assert!(!pl.violations.is_empty());
        }
    }
}

// ---------------------------------------------------------------- Loihi 2 tiles

/// Core index (into the layer's `cores`) of output neuron `o` of placed layer `g`, worked
/// out from the tile sizes without the mapper's tiling code.
fn loihi2_core_of(g: &map::GroupPlacement, s: Shape, o: usize) -> usize {
    let (c, y, x) = (o / (s.h * s.w), (o / s.w) % s.h, o % s.w);
    match g.tile {
        Some(t) => {
            let (nr, nx) = (s.h.div_ceil(t.rows), s.w.div_ceil(t.cols));
            ((c / t.channels) * nr + y / t.rows) * nx + x / t.cols
        }
        None => o / g.neurons_per_core,
    }
}

/// Every per-core limit of a loihi2-style placement (spatial tiles, shared kernels),
/// recounted by brute force over each core's neurons and their inputs.
fn check_loihi2(chip: &ChipSpec, net: &Network, p: &Placement) -> Result<(), String> {
    let Family::Loihi(lo) = &chip.family else {
        unreachable!()
    };
    let placed: Vec<&map::GroupPlacement> =
        p.layers.iter().filter(|g| !g.cores.is_empty()).collect();
    let mut all = BTreeSet::new();
    for (pos, g) in placed.iter().enumerate() {
        let l = &net.layers[net.index_of(&g.name).unwrap()];
        let s = l.out_shape;
        let n = s.len();
        if matches!(l.op, Op::Conv2d(_)) != g.tile.is_some() {
            return Err(format!("{}: convolutions and only they are tiled", l.name));
        }
        let mut neurons: Vec<Vec<usize>> = vec![Vec::new(); g.cores.len()];
        for o in 0..n {
            let k = loihi2_core_of(g, s, o);
            neurons
                .get_mut(k)
                .ok_or_else(|| format!("{}: neuron {o} on core {k} of {}", l.name, g.cores.len()))?
                .push(o);
        }
        // Output axons: distinct cores of the next layer each neuron reaches.
        let mut out = vec![BTreeSet::new(); n];
        if let Some(next) = placed.get(pos + 1) {
            let nl = &net.layers[net.index_of(&next.name).unwrap()];
            if nl.in_shape.len() == n {
                for o in 0..nl.out_shape.len() {
                    let core = loihi2_core_of(next, nl.out_shape, o);
                    for i in inputs_of(nl, o) {
                        out[i].insert(core);
                    }
                }
            }
        }
        for (k, ns) in neurons.iter().enumerate() {
            if ns.is_empty() || ns.len() > lo.neurons_per_core {
                return Err(format!("{} core {k}: {} neurons", l.name, ns.len()));
            }
            let mut per_axon: BTreeMap<usize, u64> = BTreeMap::new();
            for &o in ns {
                for i in inputs_of(l, o) {
                    *per_axon.entry(i).or_default() += 1;
                }
            }
            let axons = per_axon.len();
            let wb = l.quant.unwrap().weight_bits as u64;
            let words = match &l.op {
                Op::Conv2d(c) => {
                    let chans: BTreeSet<usize> = ns.iter().map(|&o| o / (s.h * s.w)).collect();
                    let w = (l.in_shape.c * c.kernel[0] * c.kernel[1] * chans.len()) as u64 * wb;
                    w.div_ceil(64)
                        + (axons as u64 * lo.conv_axon_bits).div_ceil(64)
                        + lo.conv_core_words
                }
                _ => per_axon
                    .values()
                    .map(|&m| (m * wb + lo.block_header_bits).div_ceil(64))
                    .sum(),
            };
            let outs: usize = ns.iter().map(|&o| out[o].len()).sum();
            if words > lo.synapse_memory_words || axons > lo.input_axons || outs > lo.output_axons {
                return Err(format!(
                    "{} core {k}: {words} words, {axons} axons, {outs} output axons",
                    l.name
                ));
            }
        }
        for &c in &g.cores {
            if !all.insert(c) {
                return Err(format!("core {c} reused"));
            }
        }
    }
    if all.len() > lo.cores {
        return Err("too many cores".into());
    }
    Ok(())
}

fn random_loihi2(npc: usize, words: u64, axons: usize, out: usize) -> ChipSpec {
    let mut c = shipped("loihi2");
    if let Family::Loihi(l) = &mut c.family {
        l.neurons_per_core = npc;
        l.synapse_memory_words = words;
        l.input_axons = axons;
        l.output_axons = out;
        l.cores = 1 << 16;
    }
    c.mesh.rows = 1 << 12;
    c
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    /// An accepted loihi2 placement (spatial tiles, shared-kernel convolutions) satisfies
    /// every per-core limit, recounted by brute force.
    #[test]
    fn accepted_loihi2_placements_satisfy_every_limit(spec in net_spec(), npc in 8usize..1100, words in 32u64..3000, axons in 300usize..8000, out in 300usize..8000) {
        let net = build(&spec, Flavour::Loihi);
        let chip = random_loihi2(npc, words, axons, out);
        let p = mapped(&chip, &net);
        if p.ok {
            prop_assert_eq!(check_loihi2(&chip, &net, &p), Ok(()));
        } else {
            prop_assert!(!p.violations.is_empty());
        }
    }
}
