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
