//! What to change when a chip rejects a network, and how full each layer's memories are.
//!
//! The hints follow from the rules themselves (the limits in the chip file, the vendor's
//! memory formulas in [`super::dynapcnn::memory`]), never from a particular network: a
//! hint names the largest value of one layer parameter that would satisfy the rule with
//! every other parameter as it is.

use serde::Serialize;

use super::{ceil_log2, dynapcnn, groups, Placement, Violation};
use crate::chip::{ChipSpec, Family};
use crate::model::Network;

/// A fix for `v`, where the rule gives one.
pub fn hint(chip: &ChipSpec, net: &Network, v: &Violation) -> Option<String> {
    let limit = v.limit.map(|x| x as u64);
    let needed = v.needed.map(|x| x as u64);
    // The DynapCNN memories are products of rounded-up factors: say which factor to cut.
    if let (Family::Dynapcnn(_), Some(layer), Some(lim)) = (&chip.family, &v.layer, limit) {
        let view = groups(net)
            .iter()
            .find(|g| g.name(net) == layer)
            .and_then(|g| g.weight_layer(net))
            .and_then(|w| dynapcnn::conv_view(net, w));
        if let Some(cv) = view {
            match v.constraint.as_str() {
                "kernel_memory" => return Some(kernel_hint(&cv, lim)),
                "neuron_memory" => return Some(neuron_hint(&cv, lim)),
                "bias_memory" => {
                    return Some(format!(
                        "bias memory is one word per output channel: reduce out_channels to <= {lim}, or drop the bias"
                    ))
                }
                _ => {}
            }
        }
    }
    match v.constraint.as_str() {
        "unsupported_neuron" => {
            return Some(format!(
                "use one of the neuron kinds {} supports: {}",
                chip.name,
                chip.support.neurons.join(", ")
            ))
        }
        "unsupported_layer" => {
            return Some(format!(
                "replace the layer with one of the kinds {} runs: {}",
                chip.name,
                chip.support.layers.join(", ")
            ))
        }
        "square_kernel" => return Some("use a square kernel (equal height and width)".into()),
        _ => {}
    }
    let lim = limit?;
    let text = match v.constraint.as_str() {
        "channels" => format!("reduce the layer's channels to <= {lim}"),
        "input_channels" => format!("feed at most {lim} input channels"),
        "input_size" => format!("crop or downsample the input to at most {lim}x{lim}"),
        "output_size" => format!(
            "the output map must be at most {lim} per side: add a stride or pooling before this layer"
        ),
        "kernel_size" => format!("use a kernel side <= {lim}"),
        "padding" => format!("use symmetric padding <= {lim}"),
        "pool_size" => format!("use a pooling window <= {lim}"),
        "input_smaller_than_kernel" => format!(
            "feed an input at least {lim} high, or use a kernel no larger than {}",
            needed.map_or("the input".to_string(), |n| n.to_string())
        ),
        "pool_larger_than_input" => format!(
            "use a pooling window that fits the layer's input (or leaves an output >= {lim}), or drop the pooling"
        ),
        "pool_spatial_split" => "shrink the layer's input until it fits one NP (fewer rows or channels, or fewer input bits), or use stride 1 and a pooling stride equal to its window".to_string(),
        "gap_input_height" => format!(
            "downsample the input of the global average pooling layer to at most {lim} rows"
        ),
        "fan_out" => format!("a layer may feed at most {lim} layers: merge its consumers"),
        "weight_bits" => format!("quantise the weights to <= {lim} bits"),
        "activation_bits" => format!("quantise the activations to <= {lim} bits"),
        "fnp_input_bits" => {
            format!("quantise the activations that feed this layer to <= {lim} bits")
        }
        "dilation" => "use dilation 1".to_string(),
        "groups" => "use groups = 1 (a plain convolution)".to_string(),
        "cores" | "nps" => format!(
            "the network needs {} {}, the chip has {lim}: use fewer or smaller layers",
            needed.map_or("more".to_string(), |n| n.to_string()),
            if v.constraint == "nps" { "NPs" } else { "cores" }
        ),
        "synapse_memory" => format!(
            "one core holds {lim} synapse words: reduce the layer's fan-in (input channels x kernel area) or its weight bits"
        ),
        "input_axons" => format!(
            "one core takes {lim} input axons: reduce the layer's fan-in (input size x channels)"
        ),
        "output_axons" => format!(
            "one core sends to {lim} destinations: reduce how many cores the next layer spreads over"
        ),
        "fnp_inputs" => format!("a fully connected layer takes at most {lim} inputs: pool or shrink its input"),
        "filters" => format!("reduce the layer's filters to <= {lim}"),
        _ => match needed {
            Some(n) if n > lim => format!("reduce from {n} to <= {lim}"),
            _ => return None,
        },
    };
    Some(text)
}

/// Kernel memory is `c_in x 2^ceil(log2(kh kw)) x 2^ceil(log2(f))` words: both the
/// kernel area and the filter count round up to powers of two.
fn kernel_hint(cv: &dynapcnn::ConvView, lim: u64) -> String {
    let area = (cv.kernel[0] * cv.kernel[1]) as u64;
    let area_words = 1u64 << ceil_log2(area);
    let f_words = 1u64 << ceil_log2(cv.f as u64);
    let per_filter = cv.c_in as u64 * area_words;
    let mut s = format!(
        "kernel memory is in_channels x 2^ceil(log2(kernel area)) x 2^ceil(log2(out_channels)) = {} x {} x {} words (a {}x{} kernel rounds up to {}, {} filters to {})",
        cv.c_in, area_words, f_words, cv.kernel[0], cv.kernel[1], area_words, cv.f, f_words
    );
    let max_f = floor_pow2(lim / per_filter.max(1));
    if max_f >= 1 {
        s += &format!("; reduce out_channels to <= {max_f}");
    } else {
        s += "; even one filter does not fit";
    }
    let max_cin = lim / (area_words * f_words).max(1);
    if max_cin >= 1 {
        s += &format!(", or in_channels to <= {max_cin}");
    }
    s
}

/// Neuron memory is `f x 2^ceil(log2(oh)) x 2^ceil(log2(ow))` words.
fn neuron_hint(cv: &dynapcnn::ConvView, lim: u64) -> String {
    let map_words =
        (1u64 << ceil_log2(cv.out_hw[0] as u64)) * (1u64 << ceil_log2(cv.out_hw[1] as u64));
    let max_f = lim / map_words.max(1);
    format!(
        "neuron memory is out_channels x 2^ceil(log2(out_h)) x 2^ceil(log2(out_w)) = {} x {} words (a {}x{} map rounds up to {}); reduce out_channels to <= {max_f}, or shrink the output map (stride, or pooling before this layer)",
        cv.f, map_words, cv.out_hw[0], cv.out_hw[1], map_words
    )
}

fn floor_pow2(n: u64) -> u64 {
    if n == 0 {
        0
    } else {
        1 << (63 - n.leading_zeros())
    }
}

/// How full one memory of one hardware layer is.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Budget {
    /// Hardware layer.
    pub layer: String,
    /// Memory kind: `kernel`, `neuron`, `bias` (DynapCNN, words); `synapse` (Loihi, words
    /// over the layer's cores), `neurons`, `input_axons`, `output_axons` (Loihi, per core);
    /// `np_weights`, `np_input` (Akida, bytes of weight and input SRAM on the fullest NP).
    pub memory: String,
    /// What the layer uses.
    pub used: u64,
    /// What it may use: the assigned core's size (DynapCNN; the largest core when none was
    /// assigned), per-core limit x cores (Loihi synapse words), the per-core limit (others).
    pub limit: u64,
}

/// The per-layer memory budget of a placement: DynapCNN's core memories, Loihi's per-core
/// memories and axon tables, Akida's NP weight and input SRAM (the fullest NP of a layer).
pub fn budget(chip: &ChipSpec, p: &Placement) -> Vec<Budget> {
    let mut out = Vec::new();
    let mut push = |layer: &str, memory: &str, used: Option<u64>, limit: u64| {
        if let Some(used) = used {
            out.push(Budget {
                layer: layer.to_string(),
                memory: memory.to_string(),
                used,
                limit,
            });
        }
    };
    match &chip.family {
        Family::Dynapcnn(d) => {
            for l in &p.layers {
                let core = l
                    .cores
                    .first()
                    .and_then(|&c| d.cores.iter().find(|x| x.id == c));
                let pick = |f: fn(&crate::chip::DynapCore) -> u64| {
                    core.map(f)
                        .unwrap_or_else(|| d.cores.iter().map(f).max().unwrap_or(0))
                };
                push(
                    &l.name,
                    "kernel",
                    l.kernel_memory,
                    pick(|c| c.kernel_memory_words),
                );
                push(
                    &l.name,
                    "neuron",
                    l.neuron_memory,
                    pick(|c| c.neuron_memory_words),
                );
                push(
                    &l.name,
                    "bias",
                    l.bias_memory,
                    pick(|c| c.bias_memory_words),
                );
            }
        }
        Family::Loihi(lo) => {
            for l in &p.layers {
                let n = l.cores.len().max(1) as u64;
                if l.synapse_memory_words.is_none() {
                    continue;
                }
                push(
                    &l.name,
                    "synapse",
                    l.synapse_memory_words,
                    lo.synapse_memory_words * n,
                );
                push(
                    &l.name,
                    "neurons",
                    Some(l.neurons_per_core as u64),
                    lo.neurons_per_core as u64,
                );
                push(&l.name, "input_axons", l.input_axons, lo.input_axons as u64);
                push(
                    &l.name,
                    "output_axons",
                    l.output_axons,
                    lo.output_axons as u64,
                );
            }
        }
        Family::Akida(a) => {
            for l in &p.layers {
                push(
                    &l.name,
                    "np_weights",
                    l.np_weight_bytes,
                    a.np_weight_memory_bytes,
                );
                if let Some(sram) = a.np_input_memory_bytes {
                    push(&l.name, "np_input", l.np_input_bytes, sram);
                }
            }
        }
    }
    out
}
