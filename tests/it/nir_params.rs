//! NIR neuron parameters that differ between the neurons of one node: kept per neuron
//! where the target holds them so (Loihi's bias), an error naming the file, the node and
//! the field where it holds one per layer (fixtures from
//! `tests/data/nir/make_param_fixtures.py`, written with the `nir` package).

use std::path::{Path, PathBuf};

use neurochip::model::{load_nir, ModelError, Network, Neuron, Reset};

use crate::common::neurochip;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/nir")
        .join(name)
}

fn ok(name: &str) -> Network {
    load_nir(&fixture(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
}

fn nir_error(name: &str) -> String {
    match load_nir(&fixture(name)) {
        Err(e @ ModelError::Nir { .. }) => {
            let text = e.to_string();
            assert!(text.contains(name), "error does not name the file: {text}");
            text
        }
        other => panic!("{name}: expected a NIR error, got {other:?}"),
    }
}

#[test]
fn per_neuron_leak_is_kept_as_bias_mant_with_one_exponent() {
    let net = ok("lif_leak_per_neuron.nir");
    let fc1 = &net.layers[net.index_of("fc1").unwrap()];
    // tau 10 steps, r 10: gain 1, dv = round(409.6), vth = 256. Bias 64 * 256 * v_leak / 10
    // = 1638.4 v_leak, rounded: 0, 819, 1638, 2458, 3277, 4096, 4915, -6554; 4096 does not
    // fit 13 signed bits, so bias_exp = 1 for the whole layer and the mantissas halve
    // (rounding half away from zero).
    assert_eq!(
        fc1.neuron,
        Neuron::Lif {
            du: 4095,
            dv: 410,
            vth: 256,
            bias_mant: 0,
            bias_exp: 1
        }
    );
    assert_eq!(
        fc1.channel.bias_mant,
        Some(vec![0, 410, 819, 1229, 1639, 2048, 2458, -3277])
    );
    // The CubaLIF's r and v_threshold differ per neuron with one ratio: vth = 256 * 2 / 1
    // = 256 * 4 / 2 = 512 for all; no bias, so nothing is kept per neuron.
    let fc2 = &net.layers[net.index_of("fc2").unwrap()];
    assert_eq!(
        fc2.neuron,
        Neuron::Lif {
            du: 818,
            dv: 205,
            vth: 512,
            bias_mant: 0,
            bias_exp: 0
        }
    );
    assert!(fc2.channel.is_empty(), "{:?}", fc2.channel);
}

#[test]
fn per_neuron_decay_or_threshold_is_an_error_naming_the_field() {
    let e = nir_error("lif_tau_per_neuron.nir");
    assert!(
        e.contains("node `lif1` (LIF)")
            && e.contains("field `tau` differs between neurons")
            && e.contains("`dv` from 102 to 410")
            && e.contains("one `du`, `dv` and `vth`"),
        "{e}"
    );
    let e = nir_error("cubalif_w_in_per_neuron.nir");
    assert!(
        e.contains("node `cuba2` (CubaLIF)")
            && e.contains("field `w_in` differs between neurons")
            && e.contains("`vth` from 256 to 512"),
        "{e}"
    );
}

#[test]
fn if_threshold_is_v_threshold_over_r_per_neuron() {
    // v_threshold = 2 r with r from 1 to 5: one threshold, 2; the conv keeps its bias per
    // channel (DynapCNN's bias is per channel).
    let net = ok("if_ratio_per_neuron.nir");
    let conv = &net.layers[net.index_of("conv").unwrap()];
    assert_eq!(
        conv.neuron,
        Neuron::If {
            threshold: 2.0,
            reset: Reset::Subtract,
            min_v: None,
            multi_spike: false
        }
    );
    assert_eq!(conv.bias, Some(vec![0.25, -0.5]));
    let e = nir_error("if_threshold_per_neuron.nir");
    assert!(
        e.contains("node `spk` (IF)")
            && e.contains("field `v_threshold` differs between neurons")
            && e.contains("from 1 to 1.5")
            && e.contains("one threshold"),
        "{e}"
    );
}

#[test]
fn cli_names_file_node_and_field_with_exit_2() {
    let r = neurochip(&[
        "map",
        "--chip",
        "speck2f",
        "--model",
        "tests/data/nir/if_threshold_per_neuron.nir",
    ]);
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(
        r.stderr.contains("if_threshold_per_neuron.nir")
            && r.stderr.contains("`spk`")
            && r.stderr.contains("`v_threshold`"),
        "{}",
        r.stderr
    );
    // The per-neuron leak maps on Loihi 2.
    let r = neurochip(&[
        "map",
        "--chip",
        "loihi2",
        "--model",
        "tests/data/nir/lif_leak_per_neuron.nir",
        "--json",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["ok"], serde_json::json!(true));
}

/// The per-neuron `bias_mant` NIR import keeps (`lif_leak_per_neuron.nir`) runs: the
/// engine takes each neuron's `bias_mant << bias_exp` and its spikes, u and v equal the
/// dense reference's at every step; and the biases matter (v differs from the same
/// network with them removed).
#[test]
fn per_neuron_bias_runs_as_the_dense_reference() {
    use neurochip::dense;
    use neurochip::engine::{Engine, Frame, Layout, RunOptions, Stimulus};
    let chip = neurochip::chip::load("loihi2").unwrap();
    let net = ok("lif_leak_per_neuron.nir");
    let mut plain = net.clone();
    let fc1 = plain.index_of("fc1").unwrap();
    plain.layers[fc1].channel.bias_mant = None;
    let frames: Vec<Frame> = (0..12)
        .map(|t| {
            let data = (0..net.input.len())
                .map(|i| u32::from((i * 7 + t * 3) % 5 == 0))
                .collect();
            Frame::new(net.input, data).unwrap()
        })
        .collect();
    let run = |net: &Network| {
        let layout = Layout::sequential(&chip, net).unwrap();
        let eng = Engine::new(&chip, net, &layout, &RunOptions::default()).unwrap();
        let mask = eng.trace_mask(None).unwrap();
        let got: Vec<_> = eng
            .simulate_traced(Stimulus::Steps(&frames), false, &mask)
            .unwrap()
            .step_traces
            .into_iter()
            .map(Option::unwrap)
            .collect();
        let (_, want) = dense::run_steps(eng.hw(), &frames).unwrap();
        for (l, (g, w)) in got.iter().zip(&want).enumerate() {
            assert_eq!(
                (&g.spikes, &g.v, &g.u),
                (&w.spikes, &w.v, &w.u),
                "layer {l}"
            );
        }
        (eng.hw().layers[0].lif_bias.clone(), got)
    };
    let (bias, got) = run(&net);
    // bias_mant (0, 410, 819, 1229, 1639, 2048, 2458, -3277) << 1.
    assert_eq!(bias, vec![0, 820, 1638, 2458, 3278, 4096, 4916, -6554]);
    let (none, base) = run(&plain);
    assert!(none.is_empty());
    assert_ne!(got[0].v, base[0].v, "the per-neuron biases change fc1's v");
}
