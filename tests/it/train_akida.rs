//! Akida quantisation-aware training: the folded integer network against the engine on every
//! training sample, learning, determinism over thread counts, the written model file, and
//! the CLI's refusals.

use std::path::Path;

use neurochip::chip;
use neurochip::dense;
use neurochip::engine::{Engine, Layout, RunOptions};
use neurochip::experiment::training_samples;
use neurochip::io::Frame;
use neurochip::model::{Network, Neuron, Op, Padding, PoolKind, Shape};
use neurochip::trace::synth::{self, SynthConfig};
use neurochip::train::akida::AkidaTrainer;
use neurochip::train::{Sample, TrainConfig};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::common::{neurochip, root, tempdir};
use super::nets::{act, conv, layer, linear, network, pool};

/// A short synthetic rally in `dir` (events, truth).
fn rally(dir: &Path, seed: u64, ms: u64, flights: u32) -> (std::path::PathBuf, std::path::PathBuf) {
    let ev = dir.join(format!("r{seed}.raw"));
    let gt = dir.join(format!("r{seed}_gt.csv"));
    let cfg = SynthConfig {
        seed,
        duration_us: ms * 1000,
        flights,
        clutter: 2,
        shot_noise_hz: 0.03,
        leak_hz: 0.03,
        ..SynthConfig::default()
    };
    let f = |p: &Path| std::io::BufWriter::new(std::fs::File::create(p).unwrap());
    synth::generate(&cfg, f(&ev), f(&gt)).unwrap();
    (ev, gt)
}

fn ball_akida() -> Network {
    neurochip::model::load(&root().join("models/ball-akida.toml")).unwrap()
}

fn cfg(epochs: usize) -> TrainConfig {
    TrainConfig {
        epochs,
        batch: 16,
        ..TrainConfig::default()
    }
}

/// The engine's output potentials (the last hardware layer) for one sample.
fn engine_out(eng: &Engine, s: &Sample, shape: Shape) -> Vec<i64> {
    let data: Vec<u32> = s.input.iter().map(|&v| v as u32).collect();
    let f = Frame::new(shape, data).unwrap();
    let tr = eng.simulate(&f, true).unwrap().traces;
    let d = dense::run(eng.hw(), &f, eng.steps()).unwrap();
    assert_eq!(tr, d, "event engine vs dense reference");
    tr.last().unwrap().output.clone()
}

#[test]
fn the_folded_network_is_the_engines_on_every_training_sample() {
    let d = tempdir("akida-fold");
    let (ev, gt) = rally(&d, 11, 1500, 3);
    let net = ball_akida();
    let samples = training_samples(&ev, &gt, 400, net.input).unwrap();
    assert!(samples.len() > 100, "{} samples", samples.len());
    let mut t = AkidaTrainer::new(&net).unwrap();
    t.fit(&samples, &[], &cfg(2), |_| {}).unwrap();
    let folded = t.fold().unwrap();
    let mut trained = net.clone();
    folded.store(&mut trained);
    // Through the files, as `train` ships them: the model file and the weights.
    neurochip::train::save_npz(&trained, &d.join("w.npz")).unwrap();
    let text = neurochip::train::emit::model_toml(&trained, "w.npz", "test").unwrap();
    std::fs::write(d.join("m.toml"), text).unwrap();
    let back = neurochip::model::load(&d.join("m.toml")).unwrap();
    assert!(back.layers[0].channel.act_step.is_some());
    let chip = chip::load("akd1000").unwrap();
    let p = neurochip::map::map(&chip, &back, &Default::default());
    assert!(p.ok, "{:?}", p.violations);
    let layout = Layout::sequential(&chip, &back).unwrap();
    let eng = Engine::new(&chip, &back, &layout, &RunOptions::default()).unwrap();
    let mut active = 0;
    for (i, s) in samples.iter().enumerate() {
        let want = folded.forward(&s.input);
        assert_eq!(engine_out(&eng, s, net.input), want, "sample {i}");
        active += usize::from(want.iter().any(|&v| v != 0));
    }
    // Against the float network's quantised forward: the same answer but where the
    // rounding of act_step / threshold to 1/16 moves a level.
    let changed = t.changed_answers(&folded, &samples);
    // Not a vacuous equality: the trained network answers.
    assert!(
        active > samples.len() / 2,
        "{active} of {} active",
        samples.len()
    );
    assert!(
        changed * 10 <= samples.len(),
        "the fold changed {changed} of {} answers",
        samples.len()
    );
}

/// 16 x 16 frames with a 3 x 3 blob of 3 events per pixel, its centre the target.
fn blobs(n: usize, seed: u64) -> Vec<Sample> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let (cx, cy) = (rng.random_range(2..14usize), rng.random_range(2..14usize));
            let mut input = vec![0f32; 256];
            for y in cy - 1..=cy + 1 {
                for x in cx - 1..=cx + 1 {
                    input[y * 16 + x] = 3.0;
                }
            }
            Sample {
                input,
                target: [cx as f32 + 0.5, cy as f32 + 0.5],
            }
        })
        .collect()
}

/// conv 8 3x3 (HRC, 8-bit) -> act -> max pool 2 -> flatten -> linear 32 (4-bit, raw).
fn blob_net() -> Network {
    let mut layers = vec![
        layer("c", conv(8, 3, 1, Padding::Same), act(4, 1.0)),
        layer(
            "p",
            pool(PoolKind::Max, 2, Padding::Explicit([0, 0])),
            Neuron::None,
        ),
        layer("f", Op::Flatten, Neuron::None),
        layer("l", linear(32), Neuron::None),
    ];
    layers[0].quant = Some(neurochip::model::Quant {
        weight_bits: 8,
        signed: true,
        weight_exp: 0,
    });
    layers[3].quant = Some(neurochip::model::Quant {
        weight_bits: 4,
        signed: true,
        weight_exp: 0,
    });
    network("blob", Shape::new(1, 16, 16), layers, 5, |i, r| {
        let b = if i == 0 { 0.3 } else { 0.1 };
        r.random_range(-b..b)
    })
}

#[test]
fn qat_learns_and_is_identical_for_any_thread_count() {
    let (train, val) = (blobs(400, 1), blobs(100, 2));
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut t = AkidaTrainer::new(&blob_net()).unwrap();
            let c = TrainConfig {
                epochs: 6,
                batch: 16,
                lr: 1e-2,
                shift_px: 2,
                ..TrainConfig::default()
            };
            let stats = t.fit(&train, &val, &c, |_| {}).unwrap();
            assert!(stats[5].loss < stats[0].loss, "{stats:?}");
            let folded = t.fold().unwrap();
            (
                t.params().to_vec(),
                stats[5].val_error_px.unwrap(),
                folded.mean_error_px(&val),
            )
        })
    };
    let (p1, float_err, folded_err) = run(1);
    assert!(float_err < 1.5, "trained error {float_err}");
    assert!(folded_err < 1.5, "folded error {folded_err}");
    let (p3, _, _) = run(3);
    assert!(
        p1.iter().zip(&p3).all(|(a, b)| a.to_bits() == b.to_bits()),
        "weights differ between 1 and 3 threads"
    );
}

#[test]
fn a_schedule_and_normal_shifts_change_the_training_and_not_its_bits_across_threads() {
    let (train, val) = (blobs(300, 1), blobs(60, 2));
    let run = |threads: usize, c: &TrainConfig| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut t = AkidaTrainer::new(&blob_net()).unwrap();
            let stats = t.fit(&train, &val, c, |_| {}).unwrap();
            (t.params().to_vec(), stats)
        })
    };
    let base = TrainConfig {
        epochs: 4,
        batch: 16,
        lr: 1e-2,
        shift_px: 3,
        ..TrainConfig::default()
    };
    let tuned = TrainConfig {
        lr_schedule: neurochip::train::LrSchedule::Cosine,
        shift_sigma_px: 1.5,
        ..base.clone()
    };
    let bits = |p: &[f32]| p.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    let (p1, stats) = run(1, &tuned);
    let (p3, _) = run(3, &tuned);
    assert_eq!(
        bits(&p1),
        bits(&p3),
        "weights differ between 1 and 3 threads"
    );
    assert!(stats[3].loss < stats[0].loss, "{stats:?}");
    let (pb, _) = run(1, &base);
    assert_ne!(bits(&p1), bits(&pb));
    // Each change alone moves the weights too.
    for one in [
        TrainConfig {
            shift_sigma_px: 0.0,
            ..tuned.clone()
        },
        TrainConfig {
            lr_schedule: neurochip::train::LrSchedule::Constant,
            ..tuned.clone()
        },
    ] {
        let (p, _) = run(1, &one);
        assert_ne!(bits(&p), bits(&p1), "{one:?}");
        assert_ne!(bits(&p), bits(&pb), "{one:?}");
    }
}

#[test]
fn only_akida_chains_train_here() {
    let net = neurochip::model::load(&root().join("models/ball-dynapcnn.toml")).unwrap();
    let e = AkidaTrainer::new(&net).unwrap_err().to_string();
    assert!(e.contains("layer `conv1`"), "{e}");
}

#[test]
fn train_cli_for_akida_writes_a_model_the_engine_runs() {
    let d = tempdir("akida-cli");
    let (ev, gt) = rally(&d, 12, 800, 2);
    let (ev, gt) = (ev.to_str().unwrap(), gt.to_str().unwrap());
    let out = d.join("w.npz");
    let o = out.to_str().unwrap();
    let base = [
        "train", "--chip", "akd1000", "--input", ev, "--gt", gt, "--val", ev, "--val-gt", gt,
        "--frames", "150",
    ];
    let with = |extra: &[&str]| {
        let mut a = base.to_vec();
        a.extend_from_slice(extra);
        neurochip(&a)
    };
    let r = with(&["--epochs", "1", "-o", o, "--json"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let j: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(j["trainer"], "akida_qat");
    assert_eq!(j["chip_ok"], true);
    assert!(j["chip_sinabs_error_px"].is_null(), "{j}");
    assert!(j["folded_val_error_px"].as_f64().is_some(), "{j}");
    let model = d.join("w.toml");
    assert_eq!(j["model_file"], model.to_str().unwrap());
    let net = neurochip::model::load(&model).unwrap();
    assert_eq!(net.layers.len(), ball_akida().layers.len());
    // Byte for byte for any thread count.
    let first = std::fs::read(&out).unwrap();
    let first_model = std::fs::read_to_string(&model).unwrap();
    let r = with(&["--epochs", "1", "-o", o, "--threads", "1"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(r.stdout.contains("folded integer network"), "{}", r.stdout);
    assert_eq!(
        std::fs::read(&out).unwrap(),
        first,
        "weights differ with 1 thread"
    );
    assert_eq!(std::fs::read_to_string(&model).unwrap(), first_model);
    // Defaults leave the header as it was before the flags existed.
    assert!(
        !first_model.contains("--lr-schedule")
            && !first_model.contains("--shift-sigma-px")
            && !first_model.contains("--target-")
    );
    // A schedule and a normal shift: in the JSON and in the header's command.
    let r = with(&[
        "--epochs",
        "2",
        "-o",
        o,
        "--json",
        "--lr-schedule",
        "step:1:0.5",
        "--shift-sigma-px",
        "1.5",
        "--target-sigma-px",
        "0.85",
        "--target-peak",
        "6",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let j: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(j["config"]["shift_sigma_px"], 1.5, "{j}");
    assert_eq!(j["config"]["lr_schedule"]["kind"], "step", "{j}");
    assert_eq!(j["config"]["lr_schedule"]["every"], 1, "{j}");
    assert!(
        (j["config"]["sigma_px"].as_f64().unwrap() - 0.85).abs() < 1e-6,
        "{j}"
    );
    assert_eq!(j["config"]["peak"], 6.0, "{j}");
    let header = std::fs::read_to_string(&model).unwrap();
    assert!(
        header.contains("--lr-schedule step:1:0.5")
            && header.contains("--shift-sigma-px 1.5")
            && header.contains("--target-sigma-px 0.85")
            && header.contains("--target-peak 6"),
        "{header}"
    );
    assert_ne!(std::fs::read(&out).unwrap(), first);

    // A model the chip rejects: exit 1 before any training (no epoch ran, nothing written).
    let rej = d.join("rej.npz");
    let r = with(&[
        "--model",
        "models/ball-dynapcnn.toml",
        "-o",
        rej.to_str().unwrap(),
    ]);
    assert_eq!(r.code, 1, "{}{}", r.stdout, r.stderr);
    assert!(
        r.stdout.contains("rejects") && !r.stdout.contains("epoch"),
        "{}",
        r.stdout
    );
    assert!(!rej.exists());
    // A diverging run stops at the epoch it diverged in.
    let r = with(&["--epochs", "3", "--lr", "1e38", "-o", o]);
    assert_eq!(r.code, 2, "{}{}", r.stdout, r.stderr);
    assert!(
        r.stderr.contains("epoch 1") && r.stderr.contains("diverged"),
        "{}",
        r.stderr
    );
    // Unwritable outputs: exit 2 naming the file, before training.
    for extra in [
        vec!["-o", "/no/such/dir/w.npz"],
        vec!["-o", o, "--model-out", "/no/such/dir/m.toml"],
    ] {
        let r = with(&extra);
        assert_eq!(r.code, 2, "{extra:?}: {}", r.stderr);
        assert!(r.stderr.contains("/no/such/dir/"), "{}", r.stderr);
    }
}
