//! Placing a network onto a chip, or rejecting it with every violated constraint named.
//!
//! The mapper first groups model layers into *hardware layers* ([`groups`]): one weight
//! layer (conv2d or linear) plus the flatten / pooling / scale layers that follow it on
//! the same path, because every family executes pooling on a layer's output path and
//! flatten is only a change of addressing. Each family module then checks its rules and
//! assigns cores:
//!
//! - [`dynapcnn`]: one hardware layer per core, the vendor's memory formulas and its
//!   Edmonds-Karp layer-to-core assignment (so neurochip picks the cores sinabs picks);
//! - [`akida`]: the HRC for the input convolution, CNPs and FNPs per the 1.0 rules, the
//!   vendor's Minimal and AllNps modes, hardware sequences;
//! - [`loihi`]: layers split across cores by neurons, synapse memory, input axons and
//!   output fan-out per core, placed along the mesh to keep hops low.
//!
//! Every violation is collected, not just the first; constraint names are stable
//! (they are a JSON contract): see [`Violation::constraint`].

use std::collections::BTreeMap;

use serde::Serialize;

use crate::chip::{ChipSpec, Family};
use crate::model::{Network, Op, Shape, Tiling};

pub mod advice;
pub mod akida;
pub mod akida_passes;
pub mod dynapcnn;
pub mod loihi;

/// One broken constraint.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Violation {
    /// Stable name: `kernel_memory`, `neuron_memory`, `bias_memory`, `core_assignment`,
    /// `cores`, `unsupported_layer`, `unsupported_neuron`, `input_size`, `input_channels`,
    /// `channels`, `output_size`, `kernel_size`, `square_kernel`, `stride`, `padding`,
    /// `dilation`, `groups`, `pool_size`, `square_pool`, `pool_stride`, `pool_padding`,
    /// `pool_position`,
    /// `pool_larger_than_input`, `pool_spatial_split`, `gap_input_height`,
    /// `input_smaller_than_kernel`, `fan_out`, `weight_bits`, `activation_bits`, `filters`, `cnp_weight_memory`,
    /// `fnp_inputs`, `fnp_input_bits`, `fnp2_count`, `nps`, `neurons_per_core`,
    /// `synapse_memory`, `input_axons`, `output_axons`.
    pub constraint: String,
    /// Hardware layer (its weight layer's name), if the violation concerns one.
    pub layer: Option<String>,
    /// Core, if the violation concerns one.
    pub core: Option<usize>,
    /// What the network needs.
    pub needed: Option<f64>,
    /// What the chip allows.
    pub limit: Option<f64>,
    /// A sentence for people.
    pub message: String,
    /// How to fix it, where the rule says ([`advice::hint`]); `null` otherwise.
    pub hint: Option<String>,
}

impl Violation {
    /// A violation with need and limit.
    pub fn new(
        constraint: &str,
        layer: Option<&str>,
        needed: Option<f64>,
        limit: Option<f64>,
        message: impl Into<String>,
    ) -> Self {
        Violation {
            constraint: constraint.to_string(),
            layer: layer.map(str::to_string),
            core: None,
            needed,
            limit,
            message: message.into(),
            hint: None,
        }
    }

    /// Same, naming a core.
    pub fn at_core(mut self, core: usize) -> Self {
        self.core = Some(core);
        self
    }
}

/// A hardware layer: a weight layer and what is folded after it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Group {
    /// Model layer indices; the first is the weight layer (unless the group is a lone
    /// non-weight layer that could not be folded).
    pub layers: Vec<usize>,
    /// Indices of the groups this one reads (empty = the network input).
    pub inputs: Vec<usize>,
    /// Indices of the groups that read this one.
    pub outputs: Vec<usize>,
}

impl Group {
    /// The weight layer, if the group has one.
    pub fn weight_layer(&self, net: &Network) -> Option<usize> {
        let first = self.layers[0];
        net.layers[first].has_weights().then_some(first)
    }
    /// Output shape of the whole group (after pooling).
    pub fn out_shape(&self, net: &Network) -> Shape {
        net.layers[*self.layers.last().unwrap()].out_shape
    }
    /// Output shape of the weight layer (before pooling).
    pub fn conv_out_shape(&self, net: &Network) -> Shape {
        net.layers[self.layers[0]].out_shape
    }
    /// Input shape of the group.
    pub fn in_shape(&self, net: &Network) -> Shape {
        net.layers[self.layers[0]].in_shape
    }
    /// Name: the first layer's.
    pub fn name<'a>(&self, net: &'a Network) -> &'a str {
        &net.layers[self.layers[0]].name
    }
}

/// Groups the layers of `net` into hardware layers. A non-weight layer is folded into the
/// group of its single input when that input's group ends with the layer's input and the
/// input feeds nothing else.
pub fn groups(net: &Network) -> Vec<Group> {
    let mut groups: Vec<Group> = Vec::new();
    let mut group_of = vec![usize::MAX; net.layers.len()];
    for (i, layer) in net.layers.iter().enumerate() {
        let foldable = !layer.has_weights()
            && layer.inputs.len() == 1
            && net.consumers(layer.inputs[0]).len() == 1;
        if foldable {
            let g = group_of[layer.inputs[0]];
            if *groups[g].layers.last().unwrap() == layer.inputs[0] {
                groups[g].layers.push(i);
                group_of[i] = g;
                continue;
            }
        }
        let mut inputs: Vec<usize> = layer.inputs.iter().map(|&j| group_of[j]).collect();
        inputs.dedup();
        let g = groups.len();
        for &src in &inputs {
            groups[src].outputs.push(g);
        }
        groups.push(Group {
            layers: vec![i],
            inputs,
            outputs: vec![],
        });
        group_of[i] = g;
    }
    groups
}

/// Where one hardware layer landed.
#[derive(Debug, Clone, Serialize)]
pub struct GroupPlacement {
    /// The weight layer's name.
    pub name: String,
    /// Kind of the weight layer (`conv2d`, `linear`, ...).
    pub kind: String,
    /// Model layer indices in the group (weight layer first).
    #[serde(skip)]
    pub layers: Vec<usize>,
    /// Names of the model layers folded into this hardware layer.
    pub members: Vec<String>,
    /// Core ids (DynapCNN cores, Akida NP ids, Loihi neuro cores); empty for the HRC.
    pub cores: Vec<usize>,
    /// Output neurons of the hardware layer (before pooling).
    pub neurons: usize,
    /// Neurons per core for split layers (output neuron i is on `cores[i / this]`).
    pub neurons_per_core: usize,
    /// DynapCNN kernel memory, words.
    pub kernel_memory: Option<u64>,
    /// DynapCNN neuron memory, words.
    pub neuron_memory: Option<u64>,
    /// DynapCNN bias memory, words.
    pub bias_memory: Option<u64>,
    /// Loihi synapse memory, 64-bit words summed over the layer's cores.
    pub synapse_memory_words: Option<u64>,
    /// Loihi neuron state memory, 64-bit state words summed over the layer's cores
    /// (neurons x the neuron model's state words).
    pub neuron_state_words: Option<u64>,
    /// Loihi input axons, most on any one core.
    pub input_axons: Option<u64>,
    /// Loihi output axons, most on any one core.
    pub output_axons: Option<u64>,
    /// Akida NP roles used (`hrc`, `cnp1`, `fnp3`, `fnp2`).
    pub np_types: Vec<String>,
    /// Loihi spatial tiles of a convolution (core `k` holds tile `k`, see [`Tiling`]);
    /// `None` where neurons are split in C-order chunks of `neurons_per_core`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tile: Option<Tiling>,
    /// Loihi: the per-core limit that kept the layer from fewer cores
    /// (`neurons_per_core`, `neuron_state_memory`, `synapse_memory`, `input_axons`,
    /// `output_axons`, or `none`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub split_bound: Option<String>,
    /// Akida hardware sequence (1-based).
    pub sequence: Option<usize>,
    /// Akida hardware pass within its sequence (1-based; see [`akida_passes`]).
    pub pass: Option<usize>,
    /// Akida: weight SRAM bytes on the layer's fullest NP (a CNP's share of the filters,
    /// an FNP3's weights); `None` for the HRC and an FNP2 (weights in external memory).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub np_weight_bytes: Option<u64>,
    /// Akida CNP: input SRAM bytes of the largest spatial part one NP holds (its rows and
    /// columns with the kernel's overlap, all channels, at the input's bits).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub np_input_bytes: Option<u64>,
}

/// Mesh distance between two connected hardware layers.
#[derive(Debug, Clone, Serialize)]
pub struct Hops {
    /// Source hardware layer.
    pub from: String,
    /// Destination hardware layer.
    pub to: String,
    /// Mean hops over all (source core, destination core) pairs.
    pub mean: f64,
    /// Largest hop count over those pairs.
    pub max: usize,
}

/// Totals.
#[derive(Debug, Clone, Serialize, Default)]
pub struct Resources {
    /// Cores used (Akida: NPs used, HRC excluded).
    pub cores: usize,
    /// Akida NPs used, HRC excluded.
    pub nps: Option<usize>,
    /// Akida hardware sequences.
    pub sequences: Option<usize>,
    /// Akida NPs by role.
    pub nps_by_type: Option<BTreeMap<String, usize>>,
    /// Akida: HRC units used (1 when the first convolution runs on the input conversion
    /// complex, else 0), not counted in `nps` as akida's own `Model.summary()` counts NPs.
    /// BrainChip's benchmark code (brainchip_devhub `get_mapping_stats`) sums the
    /// `mapping.nps` of every layer, the HRC's included: its NP count is `nps + hrc`.
    pub hrc: Option<usize>,
    /// Akida hardware passes, every sequence's in order (count, layers, NPs, program
    /// bytes and the reload clocks each adds per inference).
    pub passes: Option<Vec<akida_passes::Pass>>,
    /// Loihi synapse memory words in total.
    pub synapse_memory_words: Option<u64>,
    /// Mesh hops per connected pair of hardware layers.
    pub hops: Vec<Hops>,
    /// Loihi: per connected pair of hardware layers, the destination cores one source
    /// neuron's spike is multicast to (mean and largest).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fan_out: Option<Vec<loihi::FanOut>>,
}

/// The mapper's answer.
#[derive(Debug, Clone, Serialize)]
pub struct Placement {
    /// True when the network maps (no violations).
    pub ok: bool,
    /// Chip name.
    pub chip: String,
    /// Model name.
    pub model: String,
    /// Akida mapping mode, when relevant.
    pub mode: Option<String>,
    /// Hardware layers.
    pub layers: Vec<GroupPlacement>,
    /// Totals.
    pub resources: Resources,
    /// Every broken constraint.
    pub violations: Vec<Violation>,
    /// Remarks that are not violations (e.g. several Akida sequences).
    pub notes: Vec<String>,
    /// DynapCNN / Speck: where the input events come from (`host` or `dvs`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub input_source: Option<InputSource>,
}

/// Akida mapping modes (the vendor's `MapMode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AkidaMode {
    /// Fewest NPs.
    Minimal,
    /// Spread each convolution over as many CNPs as helps (vendor default).
    #[default]
    AllNps,
}

/// Where a DynapCNN / Speck network's input events come from.
///
/// Only the chip's own DVS is limited to its two polarity channels; events the host writes
/// into a core may carry as many channels as that core's layer takes (sinabs
/// `DynapcnnNetwork(..., dvs_input=False)`, its default).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum InputSource {
    /// Events written by the host into the first layer's core (sinabs's default).
    #[default]
    Host,
    /// Events from the chip's DVS (at most `dynapcnn.max_input_channels` channels).
    Dvs,
}

impl InputSource {
    /// The name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            InputSource::Host => "host",
            InputSource::Dvs => "dvs",
        }
    }
}

/// Options of the mapper.
#[derive(Debug, Clone, Copy, Default)]
pub struct MapOptions {
    /// Akida mode.
    pub akida_mode: AkidaMode,
    /// DynapCNN / Speck: where the input events come from.
    pub input_source: InputSource,
}

/// Maps `net` onto `chip`.
pub fn map(chip: &ChipSpec, net: &Network, opts: &MapOptions) -> Placement {
    let groups = match &chip.family {
        // Akida runs a depthwise + pointwise pair as ONE separable CNP layer.
        Family::Akida(_) => akida::fuse_separable(net, groups(net)),
        _ => groups(net),
    };
    let mut p = match &chip.family {
        Family::Dynapcnn(d) => dynapcnn::map(chip, d, net, &groups, opts.input_source),
        Family::Akida(a) => akida::map(chip, a, net, &groups, opts.akida_mode),
        Family::Loihi(l) => loihi::map(chip, l, net, &groups),
    };
    p.ok = p.violations.is_empty();
    for v in &mut p.violations {
        v.hint = advice::hint(chip, net, v);
    }
    p.resources.hops = hops(chip, net, &groups, &p.layers);
    p
}

/// An empty placement skeleton, one entry per group.
fn skeleton(chip: &ChipSpec, net: &Network, groups: &[Group]) -> Placement {
    let layers = groups
        .iter()
        .map(|g| GroupPlacement {
            name: g.name(net).to_string(),
            kind: net.layers[g.layers[0]].kind().to_string(),
            layers: g.layers.clone(),
            members: g
                .layers
                .iter()
                .map(|&i| net.layers[i].name.clone())
                .collect(),
            cores: vec![],
            neurons: g.conv_out_shape(net).len(),
            neurons_per_core: g.conv_out_shape(net).len(),
            kernel_memory: None,
            neuron_memory: None,
            bias_memory: None,
            synapse_memory_words: None,
            neuron_state_words: None,
            input_axons: None,
            output_axons: None,
            np_types: vec![],
            tile: None,
            split_bound: None,
            sequence: None,
            pass: None,
            np_weight_bytes: None,
            np_input_bytes: None,
        })
        .collect();
    Placement {
        ok: false,
        chip: chip.name.clone(),
        model: net.name.clone(),
        mode: None,
        layers,
        resources: Resources::default(),
        violations: vec![],
        notes: vec![],
        input_source: None,
    }
}

/// Checks the layer and neuron kinds of every group against the chip's support lists.
fn check_support(chip: &ChipSpec, net: &Network, groups: &[Group], out: &mut Vec<Violation>) {
    for g in groups {
        let gname = g.name(net);
        for &i in &g.layers {
            let l = &net.layers[i];
            if !chip.support.layers.iter().any(|k| k == l.kind()) {
                out.push(Violation::new(
                    "unsupported_layer",
                    Some(gname),
                    None,
                    None,
                    format!(
                        "layer `{}` is a {} layer; {} runs only {}",
                        l.name,
                        l.kind(),
                        chip.name,
                        chip.support.layers.join(", ")
                    ),
                ));
            }
            let nk = l.neuron.kind();
            let needs_check = l.has_weights() || nk != "none";
            if needs_check && !chip.support.neurons.iter().any(|k| k == nk) {
                out.push(Violation::new(
                    "unsupported_neuron",
                    Some(gname),
                    None,
                    None,
                    format!(
                        "layer `{}` uses `{nk}` neurons; {} supports {}",
                        l.name,
                        chip.name,
                        chip.support.neurons.join(", ")
                    ),
                ));
            }
        }
        if g.weight_layer(net).is_none() && !matches!(net.layers[g.layers[0]].op, Op::Flatten) {
            // A pooling (or scale) layer that could not be folded into a weight layer's
            // output path has no core to run on.
            let l = &net.layers[g.layers[0]];
            if chip.support.layers.iter().any(|k| k == l.kind()) {
                out.push(Violation::new(
                    "unsupported_layer",
                    Some(gname),
                    None,
                    None,
                    format!(
                        "layer `{}` ({}) does not follow a weight layer on its own path, so no core can run it",
                        l.name,
                        l.kind()
                    ),
                ));
            }
        }
    }
}

/// Dilated and grouped convolutions: no family here runs them.
fn check_plain_conv(c: &crate::model::Conv2d, name: &str, out: &mut Vec<Violation>) {
    if c.dilation != [1, 1] {
        out.push(Violation::new(
            "dilation",
            Some(name),
            Some(c.dilation[0].max(c.dilation[1]) as f64),
            Some(1.0),
            "dilated convolutions are not supported",
        ));
    }
    if c.groups != 1 {
        out.push(Violation::new(
            "groups",
            Some(name),
            Some(c.groups as f64),
            Some(1.0),
            "grouped convolutions are not supported",
        ));
    }
}

/// Checks declared weight bits against a limit.
fn check_weight_bits(net: &Network, g: &Group, max_bits: u32, out: &mut Vec<Violation>) {
    if let Some(w) = g.weight_layer(net) {
        if let Some(q) = net.layers[w].quant {
            if q.weight_bits > max_bits {
                out.push(Violation::new(
                    "weight_bits",
                    Some(g.name(net)),
                    Some(q.weight_bits as f64),
                    Some(max_bits as f64),
                    format!(
                        "layer `{}` is quantised to {} bits; the chip stores at most {max_bits}",
                        net.layers[w].name, q.weight_bits
                    ),
                ));
            }
        }
    }
}

fn hops(chip: &ChipSpec, net: &Network, groups: &[Group], placed: &[GroupPlacement]) -> Vec<Hops> {
    let mut v = Vec::new();
    for (gi, g) in groups.iter().enumerate() {
        for &h in &g.outputs {
            let (a, b) = (&placed[gi].cores, &placed[h].cores);
            if a.is_empty() || b.is_empty() {
                continue;
            }
            let mut sum = 0usize;
            let mut max = 0usize;
            for &x in a {
                for &y in b {
                    let d = chip.mesh.hops(x, y);
                    sum += d;
                    max = max.max(d);
                }
            }
            v.push(Hops {
                from: g.name(net).to_string(),
                to: groups[h].name(net).to_string(),
                mean: sum as f64 / (a.len() * b.len()) as f64,
                max,
            });
        }
    }
    v
}

/// `ceil(log2(n))` for n >= 1 (0 for n = 1).
pub fn ceil_log2(n: u64) -> u32 {
    if n <= 1 {
        0
    } else {
        64 - (n - 1).leading_zeros()
    }
}
