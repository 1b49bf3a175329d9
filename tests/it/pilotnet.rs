//! PilotNet LIF as shipped twice (`models/zoo/pilotnet-lif.toml` and `.nir`, the NIR one
//! written by `make_pilotnet_nir.py` with the `nir` package), and `run` on its
//! 3-channel `.npy` frames.

use std::path::Path;

use neurochip::chip;
use neurochip::engine::{Engine, GroupLayout, Layout, RunOptions};
use neurochip::map::{self, MapOptions, Placement};
use neurochip::model::{load, load_nir, load_nir_dt, Network};

use crate::common::{neurochip, npy_u8, tempdir};
use crate::nets::pilotnet_frame;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn layout(p: &Placement) -> Layout {
    Layout {
        groups: p
            .layers
            .iter()
            .map(|g| GroupLayout {
                layers: g.layers.clone(),
                cores: g.cores.clone(),
                neurons_per_core: g.neurons_per_core.max(1),
                tile: g.tile,
            })
            .collect(),
    }
}

fn both() -> (Network, Network) {
    let toml = load(&root().join("models/zoo/pilotnet-lif.toml")).unwrap();
    let nir = load_nir_dt(&root().join("models/zoo/pilotnet-lif.nir"), Some(1e-3)).unwrap();
    (toml, nir)
}

/// The NIR file (tau = 20 ms at --dt 1 ms, as snnTorch's export writes a LIF) is the same
/// network: layers, neurons and weights equal, the same placement on the same 22 cores,
/// and the same spikes on a frame.
#[test]
fn pilotnet_nir_is_the_toml_network() {
    let (toml, nir) = both();
    assert_eq!(nir.input, toml.input);
    let names = |n: &Network| n.layers.iter().map(|l| l.name.clone()).collect::<Vec<_>>();
    assert_eq!(names(&nir), names(&toml));
    for (a, b) in nir.layers.iter().zip(&toml.layers) {
        assert_eq!(a.out_shape, b.out_shape, "{}", a.name);
        assert_eq!(a.neuron, b.neuron, "{}", a.name);
        assert_eq!(a.weight, b.weight, "{}", a.name);
        assert_eq!(a.inputs, b.inputs, "{}", a.name);
    }
    let chip = chip::load("loihi2").unwrap();
    let (pa, pb) = (
        map::map(&chip, &nir, &MapOptions::default()),
        map::map(&chip, &toml, &MapOptions::default()),
    );
    assert!(pa.ok, "{:?}", pa.violations);
    assert_eq!(pa.resources.cores, 22);
    let json = |p: &Placement| {
        let mut v = serde_json::to_value(p).unwrap();
        v["model"] = serde_json::Value::Null;
        v
    };
    assert_eq!(json(&pa), json(&pb));
    let opts = RunOptions {
        steps: 8,
        ..RunOptions::default()
    };
    let frame = pilotnet_frame(&toml, 7, 0.1);
    let ea = Engine::new(&chip, &nir, &layout(&pa), &opts).unwrap();
    let eb = Engine::new(&chip, &toml, &layout(&pb), &opts).unwrap();
    let (ra, rb) = (
        ea.simulate(&frame, true).unwrap(),
        eb.simulate(&frame, true).unwrap(),
    );
    assert_eq!(ra.traces, rb.traces);
    assert!(rb.traces.iter().any(|t| t.spikes.iter().any(|&n| n > 0)));
}

/// Without --dt the file's 0.02 s time constant is refused for a run, naming the node: the
/// error that issue 10 started from, now with its remedy. `map` needs no time step (it
/// counts resources): the file maps as it is, onto the cores it takes at any --dt.
#[test]
fn pilotnet_nir_needs_its_time_step() {
    let r = neurochip(&[
        "map",
        "--chip",
        "loihi2",
        "--model",
        "models/zoo/pilotnet-lif.nir",
        "--json",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["ok"], serde_json::json!(true));
    let und = v["lif_decays_undetermined"].as_array().unwrap();
    assert!(und.iter().any(|n| n == "conv1_lif"), "{und:?}");
    let r2 = neurochip(&[
        "map",
        "--chip",
        "loihi2",
        "--model",
        "models/zoo/pilotnet-lif.nir",
        "--dt",
        "1e-3",
        "--json",
    ]);
    let v2: serde_json::Value = serde_json::from_str(&r2.stdout).unwrap();
    assert_eq!(v["resources"], v2["resources"]);
    assert_eq!(v["layers"], v2["layers"]);
    let r = neurochip(&[
        "run",
        "--chip",
        "loihi2",
        "--model",
        "models/zoo/pilotnet-lif.nir",
        "--frames",
        "1",
    ]);
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(
        r.stderr.contains("conv1_lif") && r.stderr.contains("--dt"),
        "{}",
        r.stderr
    );
    let e = load_nir(&root().join("models/zoo/pilotnet-lif.nir"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("node `conv1_lif` (LIF)") && e.contains("`tau` = 0.02") && e.contains("--dt"),
        "{e}"
    );
    let r = neurochip(&[
        "map",
        "--chip",
        "loihi2",
        "--model",
        "models/zoo/pilotnet-lif.nir",
        "--dt",
        "1e-3",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(r.stdout.contains("maps"), "{}", r.stdout);
}

/// `run` takes PilotNet's 3-channel frames as C x H x W and N x C x H x W `.npy` files:
/// the CLI's answer equals the library's on the same frame (channel-major, C order), and
/// frame 0 of a two-frame file is that same inference.
#[test]
fn pilotnet_runs_three_channel_npy_frames() {
    let (toml, _) = both();
    let (a, b) = (pilotnet_frame(&toml, 3, 0.1), pilotnet_frame(&toml, 4, 0.1));
    let bytes =
        |f: &neurochip::engine::Frame| -> Vec<u8> { f.data.iter().map(|&x| x as u8).collect() };
    let dir = tempdir("pilotnet-npy");
    let one = dir.join("one.npy");
    std::fs::write(&one, npy_u8(&[3, 66, 200], &bytes(&a))).unwrap();
    let mut two_data = bytes(&a);
    two_data.extend(bytes(&b));
    let two = dir.join("two.npy");
    std::fs::write(&two, npy_u8(&[2, 3, 66, 200], &two_data)).unwrap();
    let run = |input: &Path| -> serde_json::Value {
        let r = neurochip(&[
            "run",
            "--chip",
            "loihi2",
            "--model",
            "models/zoo/pilotnet-lif.toml",
            "--input",
            input.to_str().unwrap(),
            "--steps",
            "4",
            "--json",
            "--per-inference",
        ]);
        assert_eq!(r.code, 0, "{}", r.stderr);
        serde_json::from_str(&r.stdout).unwrap()
    };
    let (r1, r2) = (run(&one), run(&two));
    assert_eq!(r1["inferences_run"], 1);
    assert_eq!(r2["inferences_run"], 2);
    let chip = chip::load("loihi2").unwrap();
    let p = map::map(&chip, &toml, &MapOptions::default());
    let opts = RunOptions {
        steps: 4,
        ..RunOptions::default()
    };
    let eng = Engine::new(&chip, &toml, &layout(&p), &opts).unwrap();
    let want = eng.run(&[a]).unwrap();
    let inf = &want.inferences[0];
    for r in [&r1, &r2] {
        let got = &r["inferences"][0];
        assert_eq!(got["spikes"], inf.spikes);
        assert_eq!(got["synops"], inf.synops);
        assert_eq!(got["input_events"], inf.input_events);
    }
    assert!(inf.spikes > 0);
    assert_ne!(r2["inferences"][1]["spikes"], r2["inferences"][0]["spikes"]);
    let _ = std::fs::remove_dir_all(dir);
}

fn loihi2_with(state_words: u64, lif_words: u64) -> neurochip::chip::ChipSpec {
    let mut chip = chip::load("loihi2").unwrap();
    let neurochip::chip::Family::Loihi(l) = &mut chip.family else {
        panic!("loihi2 is a Loihi chip")
    };
    l.neuron_state_words = state_words;
    l.lif_state_words = lif_words;
    chip
}

/// Neuron state memory bounds a core's neurons by the neuron model's state words: on the
/// shipped chip (8192 words, one per LIF) PilotNet is unchanged and every layer reports
/// its state words; at two words per LIF the conv layers split by state memory, with
/// every core's neurons times two within the 8192 words; a neuron larger than the whole
/// memory is a violation.
#[test]
fn neuron_state_memory_bounds_the_split() {
    let (net, _) = both();
    let shipped = map::map(&chip::load("loihi2").unwrap(), &net, &MapOptions::default());
    assert!(shipped.ok);
    assert_eq!(shipped.resources.cores, 22);
    for g in &shipped.layers {
        if g.synapse_memory_words.is_some() {
            assert_eq!(g.neuron_state_words, Some(g.neurons as u64), "{}", g.name);
            assert_ne!(g.split_bound.as_deref(), Some("neuron_state_memory"));
        }
    }
    let p = map::map(&loihi2_with(8192, 2), &net, &MapOptions::default());
    assert!(p.ok, "{:?}", p.violations);
    let conv1 = p.layers.iter().find(|g| g.name == "conv1").unwrap();
    assert_eq!(conv1.split_bound.as_deref(), Some("neuron_state_memory"));
    assert_eq!(conv1.neuron_state_words, Some(2 * 76032));
    for g in p.layers.iter().filter(|g| g.synapse_memory_words.is_some()) {
        assert!(
            2 * g.neurons_per_core <= 8192,
            "{}: {}",
            g.name,
            g.neurons_per_core
        );
        // Every core's neurons, counted from the tiles or chunks, fit the state memory.
        let cores = g.cores.len();
        assert!(cores * 4096 >= g.neurons, "{}", g.name);
    }
    // conv1's 76032 neurons need at least ceil(2 * 76032 / 8192) = 19 cores now.
    assert!(conv1.cores.len() >= 19, "{}", conv1.cores.len());
    assert!(p.resources.cores > 22);
    let p = map::map(&loihi2_with(1, 2), &net, &MapOptions::default());
    assert!(!p.ok);
    let v = p
        .violations
        .iter()
        .find(|v| v.constraint == "neuron_state_memory")
        .expect("a neuron_state_memory violation");
    assert_eq!((v.needed, v.limit), (Some(2.0), Some(1.0)));
    assert_eq!(v.layer.as_deref(), Some("conv1"));
}
