//! Loihi 2 training (lava-dl's approach): gradients against central differences, the
//! fixed-point network's spikes against the engine's step by step, learning, determinism
//! over thread counts, the CLI and its refusals; the cached synthetic rallies.

use std::path::{Path, PathBuf};

use neurochip::chip;
use neurochip::engine::{Engine, Frame, Layout, RunOptions, Stimulus};
use neurochip::experiment::training_samples;
use neurochip::model::{Network, Neuron, Op, Padding, Shape};
use neurochip::trace::cache;
use neurochip::trace::synth::{self, SynthConfig};
use neurochip::train::loihi::LoihiTrainer;
use neurochip::train::{Sample, TrainConfig};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::common::{neurochip, root, tempdir};
use super::nets::{conv, layer, lif, linear, network};

fn rally_cfg(seed: u64, ms: u64, flights: u32) -> SynthConfig {
    SynthConfig {
        seed,
        duration_us: ms * 1000,
        flights,
        clutter: 2,
        shot_noise_hz: 0.03,
        leak_hz: 0.03,
        ..SynthConfig::default()
    }
}

/// A short synthetic rally in `dir` (events, truth).
fn rally(dir: &Path, seed: u64, ms: u64, flights: u32) -> (PathBuf, PathBuf) {
    let ev = dir.join(format!("r{seed}.raw"));
    let gt = dir.join(format!("r{seed}_gt.csv"));
    let f = |p: &Path| std::io::BufWriter::new(std::fs::File::create(p).unwrap());
    synth::generate(&rally_cfg(seed, ms, flights), f(&ev), f(&gt)).unwrap();
    (ev, gt)
}

fn ball_loihi2() -> Network {
    neurochip::model::load(&root().join("models/ball-loihi2.toml")).unwrap()
}

/// conv 3 3x3 (stride `s`, padding `p`) -> LIF -> flatten -> linear 8 -> LIF on 7 x 7.
fn small_net(s: usize, p: usize) -> Network {
    let layers = vec![
        layer("c", conv(3, 3, s, Padding::Explicit([p, p])), lif()),
        layer("f", Op::Flatten, Neuron::None),
        layer("l", linear(8), lif()),
    ];
    network("small", Shape::new(1, 7, 7), layers, 4, |i, r| {
        let b = if i == 0 { 0.6 } else { 0.4 };
        r.random_range(-b..b)
    })
}

#[test]
fn gradients_match_central_differences() {
    let cfg = TrainConfig {
        peak: 1.0,
        ..TrainConfig::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for (s, p, steps) in [(1, 0, 4), (2, 1, 5)] {
        let mut net = small_net(s, p);
        net.layers[0].drawn = true;
        net.layers[2].drawn = true;
        let mut t = LoihiTrainer::new(&net, steps).unwrap();
        t.set_exact(true);
        let sample = Sample {
            input: (0..49).map(|_| rng.random_range(0..2) as f32).collect(),
            target: [1.5, 2.5],
        };
        let (_, grad) = t.gradient(&sample, &cfg);
        assert!(
            grad.iter().filter(|g| g.abs() > 1e-3).count() > grad.len() / 4,
            "{grad:?}"
        );
        let eps = 1e-2f32;
        for (i, &g) in grad.iter().enumerate() {
            let p0 = t.params()[i];
            t.params_mut()[i] = p0 + eps;
            let up = t.gradient(&sample, &cfg).0;
            t.params_mut()[i] = p0 - eps;
            let down = t.gradient(&sample, &cfg).0;
            t.params_mut()[i] = p0;
            let fd = ((up - down) / (2.0 * eps as f64)) as f32;
            assert!(
                (fd - g).abs() <= 1e-4 + 1e-2 * fd.abs(),
                "stride {s}, {steps} steps, param {i}: backprop {g} vs central difference {fd}"
            );
        }
    }
}

#[test]
fn the_fixed_point_network_spikes_as_the_engine_at_every_step() {
    let d = tempdir("loihi-int");
    let (ev, gt) = rally(&d, 11, 1200, 3);
    let net = ball_loihi2();
    let samples = training_samples(&ev, &gt, 120, net.input).unwrap();
    assert!(samples.len() > 60, "{} samples", samples.len());
    let mut t = LoihiTrainer::new(&net, 20).unwrap();
    let cfg = TrainConfig {
        epochs: 1,
        batch: 16,
        ..TrainConfig::default()
    };
    t.fit(&samples, &[], &cfg, |_| {}).unwrap();
    let int = t.quantise().unwrap();
    let mut trained = net.clone();
    int.store(&mut trained);
    // Through the files, as `train` ships them.
    neurochip::train::save_npz(&trained, &d.join("w.npz")).unwrap();
    let text = neurochip::train::emit::model_toml(&trained, "w.npz", "test").unwrap();
    std::fs::write(d.join("m.toml"), text).unwrap();
    let back = neurochip::model::load(&d.join("m.toml")).unwrap();
    assert!(back
        .layers
        .iter()
        .any(|l| l.quant.is_some_and(|q| q.weight_exp != 0)));
    let chip = chip::load("loihi2").unwrap();
    let p = neurochip::map::map(&chip, &back, &Default::default());
    assert!(p.ok, "{:?}", p.violations);
    let layout = Layout::sequential(&chip, &back).unwrap();
    let opts = RunOptions {
        steps: 20,
        ..RunOptions::default()
    };
    let eng = Engine::new(&chip, &back, &layout, &opts).unwrap();
    let mask = vec![true; eng.hw().layers.len()];
    let (mut answered, mut spikes) = (0, 0u64);
    for (i, s) in samples.iter().enumerate() {
        let data: Vec<u32> = s.input.iter().map(|&v| v as u32).collect();
        let f = Frame::new(net.input, data).unwrap();
        let r = eng
            .simulate_traced(Stimulus::Repeat(&f), true, &mask)
            .unwrap();
        let want = int.spikes(&s.input);
        for (k, w) in want.iter().enumerate() {
            let st = r.step_traces[k].as_ref().unwrap();
            let got: Vec<u8> = st.spikes.iter().map(|&v| v as u8).collect();
            assert_eq!(&got, w, "sample {i}, layer {k}: spikes per step");
            spikes += w.iter().map(|&v| v as u64).sum::<u64>();
        }
        let counts = int.counts(&s.input);
        assert_eq!(r.traces.last().unwrap().output, counts, "sample {i}");
        answered += usize::from(neurochip::experiment::answered(&counts));
    }
    // Not a vacuous equality: every layer is active and the readout answers.
    assert!(spikes > 1000, "{spikes} spikes");
    assert!(answered > 0, "no sample answered");
    // The trainer's forward pass computes the same fixed point: no answer differs.
    assert_eq!(t.changed_answers(&int, &samples), 0);
}

/// 12 x 12 frames with a 3 x 3 blob, its centre the target.
fn blobs(n: usize, seed: u64) -> Vec<Sample> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let (cx, cy) = (rng.random_range(1..11usize), rng.random_range(1..11usize));
            let mut input = vec![0f32; 144];
            for y in cy - 1..=cy + 1 {
                for x in cx - 1..=cx + 1 {
                    input[y * 12 + x] = 1.0;
                }
            }
            Sample {
                input,
                target: [cx as f32 + 0.5, cy as f32 + 0.5],
            }
        })
        .collect()
}

/// conv 4 3x3 -> LIF -> flatten -> linear 24 (12 x, 12 y) -> LIF.
fn blob_net() -> Network {
    let layers = vec![
        layer("c", conv(4, 3, 1, Padding::Explicit([1, 1])), lif()),
        layer("f", Op::Flatten, Neuron::None),
        layer("l", linear(24), lif()),
    ];
    let mut net = network("blob", Shape::new(1, 12, 12), layers, 5, |i, r| {
        let b = if i == 0 { 0.5 } else { 0.05 };
        r.random_range(-b..b)
    });
    for l in &mut net.layers {
        l.drawn = l.weight.is_some();
    }
    net
}

#[test]
fn bptt_learns_and_is_identical_for_any_thread_count() {
    let (train, val) = (blobs(300, 1), blobs(100, 2));
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut t = LoihiTrainer::new(&blob_net(), 8).unwrap();
            let before = t.mean_error_px(&val);
            let c = TrainConfig {
                epochs: 6,
                batch: 16,
                lr: 1e-2,
                shift_px: 1,
                ..TrainConfig::default()
            };
            let stats = t.fit(&train, &val, &c, |_| {}).unwrap();
            assert!(stats[5].loss < stats[0].loss, "{stats:?}");
            let int = t.quantise().unwrap();
            (t.params().to_vec(), before, int.mean_error_px(&val))
        })
    };
    let (p1, before, int_err) = run(1);
    assert!(before > 3.0, "untrained error {before}");
    assert!(
        int_err < 1.5,
        "trained fixed-point error {int_err} (untrained {before})"
    );
    let (p3, _, _) = run(3);
    assert!(
        p1.iter().zip(&p3).all(|(a, b)| a.to_bits() == b.to_bits()),
        "weights differ between 1 and 3 threads"
    );
}

#[test]
fn only_lif_chains_train_here() {
    let net = neurochip::model::load(&root().join("models/ball-dynapcnn.toml")).unwrap();
    let e = LoihiTrainer::new(&net, 20).unwrap_err().to_string();
    assert!(e.contains("layer `conv1`") && e.contains("lif"), "{e}");
    assert!(LoihiTrainer::new(&ball_loihi2(), 0).is_err());
}

#[test]
fn train_cli_for_loihi_writes_a_model_the_engine_runs() {
    let d = tempdir("loihi-cli");
    let (ev, gt) = rally(&d, 12, 700, 2);
    let (ev, gt) = (ev.to_str().unwrap(), gt.to_str().unwrap());
    let out = d.join("w.npz");
    let o = out.to_str().unwrap();
    let base = [
        "train", "--chip", "loihi2", "--input", ev, "--gt", gt, "--val", ev, "--val-gt", gt,
        "--frames", "60",
    ];
    let with = |extra: &[&str]| {
        let mut a = base.to_vec();
        a.extend_from_slice(extra);
        neurochip(&a)
    };
    let r = with(&["--epochs", "1", "-o", o, "--json"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let j: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(j["trainer"], "lava_dl_cuba");
    assert_eq!(j["steps"], 20);
    assert_eq!(j["chip_ok"], true);
    assert!(j["train_cache"].is_null(), "{j}");
    assert!(j["folded_val_error_px"].as_f64().is_some(), "{j}");
    let model = d.join("w.toml");
    assert_eq!(j["model_file"], model.to_str().unwrap());
    let net = neurochip::model::load(&model).unwrap();
    assert_eq!(net.layers.len(), ball_loihi2().layers.len());
    // Loihi's default schedule halves the rate every 3 epochs, and the header's command
    // names the schedule, the default too, so that it makes the file again.
    let sched = &j["config"]["lr_schedule"];
    assert_eq!(
        (&sched["kind"], &sched["every"], &sched["factor"]),
        (&"step".into(), &3.into(), &0.5.into()),
        "{j}"
    );
    let header = std::fs::read_to_string(&model).unwrap();
    assert!(header.contains("--lr-schedule step:3:0.5"), "{header}");
    // Byte for byte for any thread count.
    let first = std::fs::read(&out).unwrap();
    let first_model = std::fs::read_to_string(&model).unwrap();
    let r = with(&["--epochs", "1", "-o", o, "--threads", "1"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(r.stdout.contains("fixed-point network"), "{}", r.stdout);
    assert_eq!(
        std::fs::read(&out).unwrap(),
        first,
        "weights differ with 1 thread"
    );
    assert_eq!(std::fs::read_to_string(&model).unwrap(), first_model);
    // The constant rate, asked for, is named in the header (it is not Loihi's default).
    let r = with(&["--epochs", "1", "--lr-schedule", "constant", "-o", o]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let header = std::fs::read_to_string(&model).unwrap();
    assert!(header.contains("--lr-schedule constant"), "{header}");
    // A diverging run stops at the epoch it diverged in.
    let r = with(&["--epochs", "3", "--lr", "1e38", "-o", o]);
    assert_eq!(r.code, 2, "{}{}", r.stdout, r.stderr);
    assert!(
        r.stderr.contains("epoch 1") && r.stderr.contains("diverged"),
        "{}",
        r.stderr
    );
    // Ground truth that does not fit the recording: exit 2 naming the file.
    let bad = d.join("bad_gt.csv");
    std::fs::write(&bad, "t_us,x,y\nnot,a,row\n").unwrap();
    let r = neurochip(&[
        "train",
        "--chip",
        "loihi2",
        "--input",
        ev,
        "--gt",
        bad.to_str().unwrap(),
        "--val",
        ev,
        "--val-gt",
        gt,
        "-o",
        o,
    ]);
    assert_eq!(r.code, 2, "{}{}", r.stdout, r.stderr);
    assert!(r.stderr.contains("bad_gt.csv"), "{}", r.stderr);
}

#[test]
fn synthetic_rallies_are_made_once_and_cached() {
    let d = tempdir("synth-cache");
    let cfg = rally_cfg(21, 300, 1);
    let a = cache::recording(&cfg, &d).unwrap();
    assert!(a.fresh);
    assert!(a.events.is_file() && a.gt.is_file());
    let bytes = std::fs::read(&a.events).unwrap();
    assert!(!bytes.is_empty());
    // The same configuration: the same files, not made again.
    let b = cache::recording(&cfg, &d).unwrap();
    assert!(!b.fresh);
    assert_eq!((&b.events, &b.gt), (&a.events, &a.gt));
    // What a fresh synthesis writes, byte for byte.
    let mut fresh = Vec::new();
    synth::generate(&cfg, &mut fresh, Vec::new()).unwrap();
    assert_eq!(bytes, fresh);
    // Another configuration: another file.
    let other = cache::recording(&rally_cfg(22, 300, 1), &d).unwrap();
    assert!(other.fresh);
    assert_ne!(other.events, a.events);
    // A half-made entry (truth missing) is made again; no temporary file is left.
    std::fs::remove_file(&a.gt).unwrap();
    assert!(cache::recording(&cfg, &d).unwrap().fresh);
    let names: Vec<String> = std::fs::read_dir(&d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), 4, "{names:?}");
    assert!(names.iter().all(|n| !n.contains(".tmp")), "{names:?}");
    // An unwritable cache: an error naming the place.
    let e = cache::recording(&rally_cfg(23, 300, 1), Path::new("/proc/no/cache"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("/proc/no/cache"), "{e}");
}
