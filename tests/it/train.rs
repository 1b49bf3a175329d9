//! Training: gradients against finite differences, that training learns, determinism over
//! thread counts, the weights file, and refusals.

use neurochip::model::{Network, Neuron, Op, Padding, PoolKind, Shape};
use neurochip::train::{save_npz, Sample, TrainConfig, Trainer};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::common::{neurochip, root, tempdir};
use super::nets::{conv, layer, linear, msif, network, pool};

/// conv (with bias) -> pool -> flatten -> linear (with bias), no neurons: a network whose
/// loss is quadratic in each parameter, so central differences are exact but for rounding.
fn linear_net(stride: usize, pad: usize, kind: PoolKind) -> Network {
    let mut c = conv(2, 3, stride, Padding::Explicit([pad, pad]));
    if let Op::Conv2d(cv) = &mut c {
        cv.bias = true;
    }
    let layers = vec![
        layer("c", c, Neuron::None),
        layer("p", pool(kind, 2, Padding::Explicit([0, 0])), Neuron::None),
        layer("f", Op::Flatten, Neuron::None),
        layer("l", linear(6), Neuron::None),
    ];
    let mut net = network("lin", Shape::new(1, 9, 9), layers, 3, |_, r| {
        r.random_range(-0.5..0.5)
    });
    net.layers[0].bias = Some(vec![0.1, -0.2]);
    if let Op::Linear(l) = &mut net.layers[3].op {
        l.bias = true;
    }
    net.layers[3].bias = Some((0..6).map(|i| i as f32 * 0.05).collect());
    net
}

#[test]
fn gradient_matches_finite_differences() {
    let cfg = TrainConfig {
        peak: 1.0,
        ..TrainConfig::default()
    };
    for (stride, pad, kind) in [(2, 1, PoolKind::Avg), (1, 0, PoolKind::Sum)] {
        let net = linear_net(stride, pad, kind);
        let mut t = Trainer::new(&net).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let s = Sample {
            input: (0..81).map(|_| rng.random_range(0.0..2.0)).collect(),
            target: [1.2, 2.0],
        };
        let (_, grad) = t.gradient(&s, &cfg);
        let eps = 1e-2f32;
        for (i, &g) in grad.iter().enumerate() {
            let p0 = t.params()[i];
            t.params_mut()[i] = p0 + eps;
            let up = t.gradient(&s, &cfg).0;
            t.params_mut()[i] = p0 - eps;
            let down = t.gradient(&s, &cfg).0;
            t.params_mut()[i] = p0;
            let fd = ((up - down) / (2.0 * eps as f64)) as f32;
            assert!(
                (fd - g).abs() <= 1e-3 * fd.abs().max(1e-2),
                "stride {stride} param {i}: backprop {g} vs finite difference {fd}"
            );
        }
    }
}

/// 16 x 16 frames with a 3 x 3 blob, its centre the target.
fn blobs(n: usize, seed: u64) -> Vec<Sample> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let (cx, cy) = (rng.random_range(2..14usize), rng.random_range(2..14usize));
            let mut input = vec![0f32; 256];
            for y in cy - 1..=cy + 1 {
                for x in cx - 1..=cx + 1 {
                    input[y * 16 + x] = 1.0;
                }
            }
            Sample {
                input,
                target: [cx as f32 + 0.5, cy as f32 + 0.5],
            }
        })
        .collect()
}

/// conv 4 3x3 -> IF -> avg pool 2 -> flatten -> linear 32 (16 x, 16 y) -> IF.
fn blob_net() -> Network {
    let layers = vec![
        layer("c", conv(4, 3, 1, Padding::Explicit([1, 1])), msif(1.0)),
        layer(
            "p",
            pool(PoolKind::Avg, 2, Padding::Explicit([0, 0])),
            Neuron::None,
        ),
        layer("f", Op::Flatten, Neuron::None),
        layer("l", linear(32), msif(1.0)),
    ];
    network("blob", Shape::new(1, 16, 16), layers, 5, |i, r| {
        let b = if i == 0 { 0.6 } else { 0.15 };
        r.random_range(-b..b)
    })
}

fn fit(threads: usize, samples: &[Sample], val: &[Sample]) -> (Vec<f32>, f64, f64) {
    let cfg = TrainConfig {
        epochs: 8,
        batch: 16,
        lr: 1e-2,
        // Small shifts: the blobs stay inside the 16 x 16 frame, and the shifts' draws are
        // part of what must not depend on the thread count.
        shift_px: 2,
        ..TrainConfig::default()
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let mut t = Trainer::new(&blob_net()).unwrap();
        let before = t.mean_error_px(val);
        let stats = t.fit(samples, val, &cfg, |_| {}).unwrap();
        assert_eq!(stats.len(), 8);
        assert!(stats[7].loss < stats[0].loss, "{stats:?}");
        (t.params().to_vec(), before, stats[7].val_error_px.unwrap())
    })
}

#[test]
fn training_learns_and_is_identical_for_any_thread_count() {
    let (train, val) = (blobs(400, 1), blobs(100, 2));
    let (p1, before, after) = fit(1, &train, &val);
    // Untrained, the guess is about half the frame off; trained, within a pixel.
    assert!(before > 4.0, "untrained error {before}");
    assert!(after < 1.0, "trained error {after} (untrained {before})");
    let (p3, _, _) = fit(3, &train, &val);
    assert!(
        p1.iter().zip(&p3).all(|(a, b)| a.to_bits() == b.to_bits()),
        "weights differ between 1 and 3 threads"
    );
}

#[test]
fn the_weight_max_term_shrinks_each_layers_largest_weight() {
    let train = blobs(200, 3);
    let largest = |penalty: f32| {
        let mut t = Trainer::new(&blob_net()).unwrap();
        let cfg = TrainConfig {
            epochs: 4,
            batch: 16,
            lr: 1e-2,
            shift_px: 0,
            weight_max_penalty: penalty,
            ..TrainConfig::default()
        };
        t.fit(&train, &[], &cfg, |_| {}).unwrap();
        let mut net = blob_net();
        t.store(&mut net);
        net.layers
            .iter()
            .filter_map(|l| l.weight.as_ref())
            .map(|w| w.data.iter().fold(0f32, |m, &v| m.max(v.abs())))
            .collect::<Vec<f32>>()
    };
    let (free, held) = (largest(0.0), largest(0.5));
    for (a, b) in free.iter().zip(&held) {
        assert!(
            b < a,
            "largest weights without the term {free:?}, with it {held:?}"
        );
    }
}

#[test]
fn weights_file_round_trips_through_a_model() {
    let d = tempdir("train-npz");
    let src = std::fs::read_to_string(root().join("models/ball-dynapcnn.toml")).unwrap();
    let net = neurochip::model::load(&root().join("models/ball-dynapcnn.toml")).unwrap();
    let mut t = Trainer::new(&net).unwrap();
    for (i, p) in t.params_mut().iter_mut().enumerate() {
        *p = (i as f32 * 0.001).sin();
    }
    let mut trained = net.clone();
    t.store(&mut trained);
    save_npz(&trained, &d.join("w.npz")).unwrap();
    // Entries carry the zip epoch (DOS date 1980-01-01, time 0), not the clock: retraining
    // reproduces a weights file byte for byte.
    let bytes = std::fs::read(d.join("w.npz")).unwrap();
    assert_eq!(&bytes[..4], b"PK\x03\x04");
    assert_eq!(&bytes[10..14], &[0, 0, 0x21, 0]);
    let toml = src.replace("[weights]\nseed = 1", "[weights]\nfile = \"w.npz\"");
    assert_ne!(toml, src);
    std::fs::write(d.join("m.toml"), toml).unwrap();
    let back = neurochip::model::load(&d.join("m.toml")).unwrap();
    for (a, b) in trained.layers.iter().zip(&back.layers) {
        assert_eq!(a.weight, b.weight, "layer {}", a.name);
    }
}

/// A full disk must fail the save, not leave a corrupt file behind a success.
#[cfg(target_os = "linux")]
#[test]
fn saving_to_a_full_disk_is_an_error() {
    let full = std::path::Path::new("/dev/full");
    if full.exists() {
        // Small enough to sit in the write buffer until the archive is closed.
        let tiny = network(
            "tiny",
            Shape::new(1, 1, 2),
            vec![layer("l", linear(2), msif(1.0))],
            0,
            |_, _| 0.5,
        );
        let e = save_npz(&tiny, full).unwrap_err().to_string();
        assert!(e.contains("/dev/full"), "{e}");
    }
}

#[test]
fn only_if_chains_train() {
    let net = neurochip::model::load(&root().join("models/ball-loihi2.toml")).unwrap();
    let e = Trainer::new(&net).unwrap_err().to_string();
    assert!(e.contains("lif") && e.contains("layer `"), "{e}");
    let mut t = Trainer::new(&blob_net()).unwrap();
    let short = [Sample {
        input: vec![0.0; 10],
        target: [0.0, 0.0],
    }];
    let e = t
        .fit(&short, &[], &TrainConfig::default(), |_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("10 input values") && e.contains("256"), "{e}");
    // Speck cannot run the LIF model: exit 1 before any training, the chip's reason named.
    let r = neurochip(&["train", "--model", "models/ball-loihi2.toml", "-o", "x.npz"]);
    assert_eq!(r.code, 1, "{}", r.stderr);
    assert!(
        r.stdout.contains("rejects") && r.stdout.contains("lif"),
        "{}",
        r.stdout
    );
}

#[test]
fn train_cli_writes_weights_and_checks_them_on_the_chip() {
    let d = tempdir("train-cli");
    let rec = d.join("t.raw");
    let r = neurochip(&[
        "synth",
        "-o",
        rec.to_str().unwrap(),
        "--duration-s",
        "0.6",
        "--flights",
        "1",
        "--seed",
        "5",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let gt = d.join("t_gt.csv");
    let out = d.join("w.npz");
    // Trains on the recording and validates on it too, with `extra` arguments.
    let train = |extra: &[&str]| {
        let (rec, gt, out) = (
            rec.to_str().unwrap(),
            gt.to_str().unwrap(),
            out.to_str().unwrap(),
        );
        let mut args = vec![
            "train", "--input", rec, "--val", rec, "--val-gt", gt, "-o", out,
        ];
        args.extend_from_slice(extra);
        neurochip(&args)
    };
    let r = train(&["--epochs", "2", "--frames", "150", "--json"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let j: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(j["epochs"].as_array().unwrap().len(), 2);
    assert!(j["train_samples"].as_u64().unwrap() > 50, "{j}");
    assert!(
        j["val_error_px"].as_f64().is_some_and(|v| v.is_finite()),
        "{j}"
    );
    assert_eq!(j["chip_ok"], true);
    // Two epochs of 150 frames may leave the network silent: then every frame is counted
    // silent and there is no error, never an error scored from a silent output.
    let val = j["val_samples"].as_u64().unwrap();
    for rule in ["chip_sinabs", "chip_rule"] {
        let err = &j[format!("{rule}_error_px")];
        let silent = j[format!("{rule}_silent_frames")].as_u64().unwrap();
        assert!(silent <= val, "{j}");
        assert_eq!(err.is_null(), silent == val, "{rule}: {j}");
    }
    assert!(out.exists());
    assert!(j["chip_rule_stage"].is_null(), "off by default: {j}");
    assert_eq!(j["config"]["sigma_px"], 1.5, "{j}");
    assert_eq!(j["config"]["peak"], 4.0, "{j}");
    // The target bump's width and height: in the config, and they move the weights.
    let plain = std::fs::read(&out).unwrap();
    let r = train(&[
        "--epochs",
        "2",
        "--frames",
        "150",
        "--json",
        "--target-sigma-px",
        "0.85",
        "--target-peak",
        "8",
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let jt: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert!(
        (jt["config"]["sigma_px"].as_f64().unwrap() - 0.85).abs() < 1e-6,
        "{jt}"
    );
    assert_eq!(jt["config"]["peak"], 8.0, "{jt}");
    assert_ne!(std::fs::read(&out).unwrap(), plain);
    assert_eq!(j["chip_rule_paper_steps"], 8);
    // The chip-rule stage after the sinabs one, and on its own from the model's weights.
    for sinabs_epochs in ["1", "0"] {
        let r = train(&[
            "--epochs",
            sinabs_epochs,
            "--frames",
            "150",
            "--chip-rule-epochs",
            "2",
            "--chip-rule-loss",
            "softmax",
            "--json",
        ]);
        assert_eq!(r.code, 0, "{}", r.stderr);
        let j: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
        let st = &j["chip_rule_stage"];
        assert_eq!(st["steps"], 8, "{j}");
        let e = st["epochs"].as_array().unwrap();
        assert_eq!(e.len(), 3, "epoch 0 and two: {j}");
        assert!(
            e[0]["loss"].is_null() && e[1]["loss"].as_f64().is_some(),
            "{j}"
        );
        assert!(st["best_epoch"].as_u64().unwrap() <= 2, "{j}");
        let silent = j["chip_rule_paper_steps_silent_frames"].as_u64().unwrap();
        assert_eq!(
            j["chip_rule_paper_steps_error_px"].is_null(),
            silent == val,
            "{j}"
        );
    }
    // The chip-rule stage from the shipped weights, where it moves them (epoch 2 kept):
    // without the sinabs term, explicitly 0 or left out, the weights are the bytes the
    // code made before the term existed (FNV-1a of the `.npz`, pinned with main's binary
    // at 02a4c63, before the term, on this command and the shipped weights; rerun that
    // binary to re-pin if the shipped DynapCNN weights change).
    let stage = |extra: &[&str]| {
        let mut args = vec![
            "--model",
            "models/ball-dynapcnn-trained.toml",
            "--epochs",
            "0",
            "--frames",
            "150",
            "--chip-rule-epochs",
            "2",
            "--chip-rule-lr",
            "3e-4",
            "--json",
        ];
        args.extend_from_slice(extra);
        let r = train(&args);
        assert_eq!(r.code, 0, "{}", r.stderr);
        let j: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
        (fnv1a(&std::fs::read(&out).unwrap()), j)
    };
    let (h, j) = stage(&[]);
    let st = &j["chip_rule_stage"];
    assert_eq!(st["best_epoch"], 2, "{j}");
    assert_eq!(st["sinabs_weight"], 0.0, "{j}");
    assert_eq!(st["criterion"], "chip_rule_error", "{j}");
    assert_eq!(j["config"]["chip_rule_sinabs_weight"], 0.0, "{j}");
    assert_eq!(
        h, 0x526a_e3de_fca8_7ec6,
        "the chip-rule stage's bytes changed"
    );
    assert_eq!(stage(&["--chip-rule-sinabs-weight", "0"]).0, h);
    // With the term: other weights, chosen on the larger of the two rules' errors.
    let (hw, j) = stage(&["--chip-rule-sinabs-weight", "2"]);
    assert_ne!(hw, h);
    let st = &j["chip_rule_stage"];
    assert_eq!(st["sinabs_weight"], 2.0, "{j}");
    assert_eq!(st["criterion"], "max_of_chip_rule_and_sinabs_error", "{j}");
    assert_eq!(j["config"]["chip_rule_sinabs_weight"], 2.0, "{j}");
    let e = st["epochs"].as_array().unwrap();
    let score = |k: &serde_json::Value| k["val_score_px"].as_f64().unwrap();
    for k in e {
        let (c, b) = (
            k["val_error_px"].as_f64().unwrap(),
            k["val_sinabs_error_px"].as_f64().unwrap(),
        );
        assert_eq!(score(k), c.max(b), "{k}");
    }
    let best = st["best_epoch"].as_u64().unwrap() as usize;
    assert!(e.iter().all(|k| score(&e[best]) <= score(k)), "{j}");
    // A chip-rule stage elsewhere than on DynapCNN, or a bad rate: refused before training.
    for bad in [
        vec![
            "--epochs",
            "0",
            "--chip-rule-epochs",
            "1",
            "--chip",
            "loihi2",
        ],
        vec!["--chip-rule-lr=nan"],
    ] {
        let mut args = bad.clone();
        args.extend(["--frames", "50"]);
        let r = train(&args);
        assert_eq!(r.code, 2, "{bad:?}: {}{}", r.stdout, r.stderr);
        assert!(r.stderr.contains("--"), "{}", r.stderr);
    }
    // A chip that rejects the network: exit 1, said so, before any training.
    let r = train(&[
        "--epochs",
        "1",
        "--frames",
        "50",
        "--chip",
        "loihi2",
        "--model",
        "models/ball-dynapcnn.toml",
    ]);
    assert_eq!(r.code, 1, "{}{}", r.stdout, r.stderr);
    assert!(r.stdout.contains("rejects"), "{}", r.stdout);
    assert!(!r.stdout.contains("epoch"), "{}", r.stdout);
    // A diverging run stops at the epoch it diverged in, exit 2.
    let r = train(&["--epochs", "3", "--frames", "150", "--lr", "1e38"]);
    assert_eq!(r.code, 2, "{}{}", r.stdout, r.stderr);
    assert!(
        r.stderr.contains("epoch 1") && r.stderr.contains("diverged"),
        "{}",
        r.stderr
    );
    for (bad, says) in [
        (vec!["--epochs", "0"], "--epochs"),
        (vec!["--frames", "0"], "--frames"),
        (vec!["--weight-max-penalty=nan"], "--weight-max-penalty"),
        (vec!["--synops-weight=nan"], "--synops-weight"),
        (vec!["--synops-weight=-1"], "--synops-weight"),
        (
            vec!["--chip-rule-sinabs-weight=nan"],
            "--chip-rule-sinabs-weight",
        ),
        (
            vec!["--chip-rule-sinabs-weight=-1"],
            "--chip-rule-sinabs-weight",
        ),
        (vec!["--shift-sigma-px=-1"], "--shift-sigma-px"),
        (vec!["--shift-sigma-px=nan"], "--shift-sigma-px"),
        (vec!["--target-sigma-px=0"], "--target-sigma-px"),
        (vec!["--target-sigma-px=nan"], "--target-sigma-px"),
        (vec!["--target-peak=-1"], "--target-peak"),
        (vec!["--target-peak=nan"], "--target-peak"),
        (vec!["--lr-schedule", "linear"], "step:EVERY:FACTOR"),
        (vec!["--lr-schedule", "step:0:0.5"], "step:EVERY:FACTOR"),
        (vec!["--lr-schedule", "step:2:1.5"], "step:EVERY:FACTOR"),
        (vec!["--input", "x.npy"], "x.npy"),
        (vec!["-o", "/no/such/dir/w.npz"], "/no/such/dir/w.npz"),
    ] {
        let mut args = vec!["train"];
        if !bad.contains(&"-o") {
            args.extend(["-o", "w.npz"]);
        }
        args.extend(bad.iter().copied());
        let r = neurochip(&args);
        assert_eq!(r.code, 2, "{bad:?}: {}", r.stderr);
        assert!(r.stderr.contains(says), "{bad:?}: {}", r.stderr);
    }
}

/// FNV-1a, 64 bits: a pinned fingerprint of a file's bytes.
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// conv 2 3x3 s2 -> IF -> conv 2 3x3 -> IF -> avg pool 2 -> flatten -> linear 4 -> IF, with
/// positive weights: on positive inputs every pre-activation stays above zero, where the
/// surrogate (1 / threshold) is the floor's mean slope, so central differences over steps
/// of many spikes check the synops term's gradient. Thresholds keep the counts between
/// thousands and about 10^5 (exact in f32), so that each floor's rounding is small.
fn positive_net() -> Network {
    let layers = vec![
        layer("a", conv(2, 3, 2, Padding::Explicit([1, 1])), msif(1e-4)),
        layer("b", conv(2, 3, 1, Padding::Explicit([1, 1])), msif(1.0)),
        layer(
            "p",
            pool(PoolKind::Avg, 2, Padding::Explicit([0, 0])),
            Neuron::None,
        ),
        layer("f", Op::Flatten, Neuron::None),
        layer("l", linear(4), msif(100.0)),
    ];
    network("pos", Shape::new(1, 9, 9), layers, 4, |_, r| {
        r.random_range(0.1..0.5)
    })
}

#[test]
fn the_synops_terms_gradient_matches_central_differences() {
    let net = positive_net();
    let mut t = Trainer::new(&net).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let s = Sample {
        input: (0..81).map(|_| rng.random_range(0.5..2.0)).collect(),
        target: [0.5, 1.5],
    };
    let lam = 1e-4f32;
    let on = TrainConfig {
        synops_weight: lam,
        ..TrainConfig::default()
    };
    let off = TrainConfig::default();
    // The term alone: the MSE parts of the two losses come from the same forward pass.
    let term = |t: &Trainer| t.gradient(&s, &on).0 - t.gradient(&s, &off).0;
    let (l_on, g_on) = t.gradient(&s, &on);
    let (l_off, g_off) = t.gradient(&s, &off);
    assert!(
        ((l_on - l_off) - lam as f64 * t.synops(&s.input)).abs() <= 1e-6 * l_on.abs(),
        "the term is the weight times the count"
    );
    let g: Vec<f32> = g_on.iter().zip(&g_off).map(|(a, b)| a - b).collect();
    let scale = g.iter().fold(0f32, |m, v| m.max(v.abs()));
    assert!(scale > 0.0);
    // Each activation is linear in one weight while every pre-activation stays positive,
    // so the step can be large: it stays inside the weights' range (0.1..0.5).
    let eps = 0.05f32;
    let mut nonzero = 0;
    for (i, &gi) in g.iter().enumerate() {
        let p0 = t.params()[i];
        t.params_mut()[i] = p0 + eps;
        let up = term(&t);
        t.params_mut()[i] = p0 - eps;
        let down = term(&t);
        t.params_mut()[i] = p0;
        let fd = ((up - down) / (2.0 * eps as f64)) as f32;
        assert!(
            (fd - gi).abs() <= 0.02 * fd.abs() + 1e-4 * scale,
            "param {i}: backprop {gi} vs central difference {fd}"
        );
        nonzero += (fd != 0.0) as usize;
    }
    // The first two layers' weights move the count; the last layer's (whose spikes leave
    // the chip) do not.
    assert_eq!(nonzero, 2 * 9 + 2 * 2 * 9, "{g:?}");
}

/// conv 2 3x3 (padding 1) -> IF -> sum pool 2 -> flatten -> linear 2 -> IF, every weight
/// 0.5 at threshold 1, so the engine's 8-bit weights are exact and one sinabs step spikes
/// as the float trainer does.
fn halves_net(kind: PoolKind) -> Network {
    let layers = vec![
        layer("c", conv(2, 3, 1, Padding::Explicit([1, 1])), msif(1.0)),
        layer("p", pool(kind, 2, Padding::Explicit([0, 0])), Neuron::None),
        layer("f", Op::Flatten, Neuron::None),
        layer("l", linear(2), msif(1.0)),
    ];
    network("halves", Shape::new(1, 4, 4), layers, 1, |_, _| 0.5)
}

#[test]
fn the_synops_count_is_the_chips_on_a_hand_case_and_the_engines() {
    // One event at the corner (0, 0) of the 4 x 4 input: it reaches 2 channels x 4
    // positions (the 3 x 3 windows centred on (0..2, 0..2)) = 8 synops. Each of those 8
    // neurons gets 0.5: no spike. Two events there: 1.0, each fires once: the 8 spikes are
    // in pool windows (0, 0) of each channel, each reaching the 2 linear neurons: 16 more.
    let t = Trainer::new(&halves_net(PoolKind::Sum)).unwrap();
    let mut input = vec![0f32; 16];
    input[0] = 1.0;
    assert_eq!(t.synops(&input), 8.0);
    input[0] = 2.0;
    assert_eq!(t.synops(&input), 2.0 * 8.0 + 16.0);
    // Avg pooling is sum pooling on the chip: the same count, not a quarter of it.
    let ta = Trainer::new(&halves_net(PoolKind::Avg)).unwrap();
    assert_eq!(ta.synops(&input), 2.0 * 8.0 + 16.0);
    // An event at (1, 1) is in the 3 x 3 windows centred on (0..=2, 0..=2): 9 positions x
    // 2 channels.
    let mut mid = vec![0f32; 16];
    mid[5] = 1.0;
    assert_eq!(t.synops(&mid), 18.0);

    // The engine, sinabs rule, one step, on random event frames: the same total.
    use neurochip::engine::{DynapRule, Engine, Frame, Layout, RunOptions};
    let chip = neurochip::chip::load("speck2f").unwrap();
    let net = halves_net(PoolKind::Sum);
    let opts = RunOptions {
        dynapcnn_rule: DynapRule::Sinabs,
        ..RunOptions::default()
    };
    let layout = Layout::sequential(&chip, &net).unwrap();
    let e = Engine::new(&chip, &net, &layout, &opts).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..5 {
        let counts: Vec<u32> = (0..16).map(|_| rng.random_range(0..4u32)).collect();
        let f: Vec<f32> = counts.iter().map(|&c| c as f32).collect();
        let r = e
            .run(&[Frame::new(Shape::new(1, 4, 4), counts.clone()).unwrap()])
            .unwrap();
        assert_eq!(r.synops as f64, t.synops(&f), "frame {counts:?}");
    }
}

/// A positive synops weight lowers the count, and gives the same weights for any thread
/// count (as weight 0 does). That weight 0 is byte for byte the trainer before the term
/// existed was checked against main's binary (the note); the code path adds nothing then.
#[test]
fn the_synops_term_off_is_the_old_trainer_and_on_lowers_the_count_for_any_threads() {
    let (train, val) = (blobs(200, 5), blobs(50, 6));
    let run = |threads: usize, lam: f32| {
        let cfg = TrainConfig {
            epochs: 4,
            batch: 16,
            lr: 1e-2,
            shift_px: 2,
            synops_weight: lam,
            ..TrainConfig::default()
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut t = Trainer::new(&blob_net()).unwrap();
            let stats = t.fit(&train, &val, &cfg, |_| {}).unwrap();
            (t.params().to_vec(), stats)
        })
    };
    let (p0, s0) = run(2, 0.0);
    let (p0b, _) = run(1, 0.0);
    assert!(p0.iter().zip(&p0b).all(|(a, b)| a.to_bits() == b.to_bits()));
    // The reported count is the float network's after the last epoch.
    let mut t0 = Trainer::new(&blob_net()).unwrap();
    t0.params_mut().copy_from_slice(&p0);
    assert_eq!(s0[3].train_synops, Some(t0.mean_error_and_synops(&train).1));
    let (pa, sa) = run(1, 2e-4);
    let (pb, _) = run(3, 2e-4);
    assert!(
        pa.iter().zip(&pb).all(|(a, b)| a.to_bits() == b.to_bits()),
        "weights differ between 1 and 3 threads"
    );
    let (c0, ca) = (s0[3].train_synops.unwrap(), sa[3].train_synops.unwrap());
    assert!(
        ca < 0.8 * c0,
        "synops per frame without the term {c0}, with it {ca}"
    );
}
