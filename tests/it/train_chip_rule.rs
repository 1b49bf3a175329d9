//! The DynapCNN chip-rule stage of `train`: its forward pass against the engine's chip rule
//! (every layer's spikes and the output, over the paper's 8 presentations, on rally frames
//! and on the trained weights), that it lowers its loss and is identical for any thread
//! count, the softmax loss's gradient, and its refusals.

use std::path::{Path, PathBuf};

use neurochip::chip;
use neurochip::engine::{Engine, Frame, Layout, RunOptions, Stimulus};
use neurochip::experiment::training_samples;
use neurochip::model::Network;
use neurochip::trace::synth::{self, SynthConfig};
use neurochip::train::chip_rule::{softmax_loss, ChipLoss, ChipRuleTrainer};
use neurochip::train::{Sample, TrainConfig, Trainer};

use super::common::{root, tempdir};

/// A short synthetic rally in `dir` (events, truth), the training rally's settings.
fn rally(dir: &Path, seed: u64, ms: u64, flights: u32) -> (PathBuf, PathBuf) {
    let cfg = SynthConfig {
        seed,
        duration_us: ms * 1000,
        flights,
        clutter: 2,
        shot_noise_hz: 0.03,
        leak_hz: 0.03,
        ..SynthConfig::default()
    };
    let ev = dir.join(format!("r{seed}.raw"));
    let gt = dir.join(format!("r{seed}_gt.csv"));
    let f = |p: &Path| std::io::BufWriter::new(std::fs::File::create(p).unwrap());
    synth::generate(&cfg, f(&ev), f(&gt)).unwrap();
    (ev, gt)
}

fn model(name: &str) -> Network {
    neurochip::model::load(&root().join(format!("models/{name}.toml"))).unwrap()
}

#[test]
fn the_chip_rule_forward_spikes_as_the_engine() {
    let d = tempdir("chip-rule-fwd");
    let (ev, gt) = rally(&d, 13, 900, 3);
    let chip = chip::load("speck2f").unwrap();
    // The shipped trained weights (a network that answers) and the random start.
    for name in ["ball-dynapcnn-trained", "ball-dynapcnn"] {
        let net = model(name);
        let samples = training_samples(&ev, &gt, 90, net.input).unwrap();
        assert!(samples.len() > 40, "{} samples", samples.len());
        let t = ChipRuleTrainer::new(&net, &chip, 8).unwrap();
        let hw = t.hw().unwrap();
        let layout = Layout::sequential(&chip, &net).unwrap();
        let opts = RunOptions {
            steps: 8,
            ..RunOptions::default()
        };
        let eng = Engine::new(&chip, &net, &layout, &opts).unwrap();
        let (mut spikes, mut answered) = (0u64, 0);
        for (i, s) in samples.iter().enumerate() {
            let data: Vec<u32> = s.input.iter().map(|&v| v as u32).collect();
            let f = Frame::new(net.input, data).unwrap();
            let r = eng
                .simulate_traced(Stimulus::Repeat(&f), true, &[])
                .unwrap();
            let got = t.chip_forward(&hw, &s.input);
            for (k, want) in r.traces.iter().enumerate() {
                let w: Vec<u32> = want.spikes.iter().map(|&v| v as u32).collect();
                assert_eq!(got.spikes[k], w, "{name}, sample {i}, layer {k}: spikes");
                spikes += w.iter().map(|&v| v as u64).sum::<u64>();
            }
            let out: Vec<i64> = got.output.iter().map(|&v| v as i64).collect();
            assert_eq!(r.traces.last().unwrap().output, out, "{name}, sample {i}");
            answered += usize::from(neurochip::experiment::answered(&out));
        }
        // Not a vacuous equality: layers fire and (trained) the readout answers.
        assert!(spikes > 1000, "{name}: {spikes} spikes");
        if name == "ball-dynapcnn-trained" {
            assert!(answered > samples.len() / 2, "{answered} answered");
        }
    }
}

/// Samples of the cached-free short rally, for the learning and determinism test.
fn rally_samples(d: &Path, seed: u64, ms: u64, net: &Network) -> Vec<Sample> {
    let (ev, gt) = rally(d, seed, ms, 3);
    training_samples(&ev, &gt, 10_000, net.input).unwrap()
}

#[test]
fn the_stage_lowers_its_loss_and_is_identical_for_any_thread_count() {
    let d = tempdir("chip-rule-fit");
    let net = model("ball-dynapcnn-trained");
    let all = rally_samples(&d, 21, 1500, &net);
    let train: Vec<Sample> = all.iter().step_by(6).cloned().collect();
    let val: Vec<Sample> = all.iter().skip(3).step_by(6).cloned().collect();
    assert!(train.len() > 100, "{} samples", train.len());
    let chip = chip::load("speck2f").unwrap();
    let run = |threads: usize, loss: ChipLoss| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut t = ChipRuleTrainer::new(&net, &chip, 8).unwrap();
            t.set_loss(loss);
            let cfg = TrainConfig {
                epochs: 3,
                batch: 16,
                lr: 2e-4,
                ..TrainConfig::default()
            };
            let (stats, best) = t.fit(&train, &val, &cfg, |_| {}).unwrap();
            (t.params().to_vec(), stats, best)
        })
    };
    for loss in [ChipLoss::Mse, ChipLoss::Softmax] {
        let (p1, stats, best) = run(1, loss);
        assert_eq!(stats.len(), 4, "epoch 0 and three epochs");
        assert!(stats[0].loss.is_none());
        let l: Vec<f64> = stats[1..].iter().map(|s| s.loss.unwrap()).collect();
        assert!(l[2] < l[0], "{loss:?}: loss did not fall: {l:?}");
        // The kept epoch is the one with the lowest validation error, epoch 0 included.
        let v: Vec<f64> = stats.iter().map(|s| s.val_error_px.unwrap()).collect();
        let min = v.iter().cloned().fold(f64::INFINITY, f64::min);
        assert_eq!(v[best], min, "{loss:?}: kept epoch {best} of {v:?}");
        // The kept parameters are that epoch's: their chip-rule error is its figure.
        let mut tr = Trainer::new(&net).unwrap();
        tr.params_mut().copy_from_slice(&p1);
        let mut kept = net.clone();
        tr.store(&mut kept);
        let t = ChipRuleTrainer::new(&kept, &chip, 8).unwrap();
        assert_eq!(t.chip_error(&t.hw().unwrap(), &val).0, min);
        let (p3, _, _) = run(3, loss);
        assert!(
            p1.iter().zip(&p3).all(|(a, b)| a.to_bits() == b.to_bits()),
            "{loss:?}: weights differ between 1 and 3 threads"
        );
    }
}

#[test]
fn softmax_loss_gradient_matches_central_differences() {
    let out: Vec<f32> = (0..16).map(|i| ((i * 7) % 5) as f32 * 0.6).collect();
    let target = [2.3, 5.9];
    let (_, g) = softmax_loss(&out, target, 1.5);
    let eps = 1e-2f32;
    for i in 0..out.len() {
        let mut up = out.clone();
        up[i] += eps;
        let mut down = out.clone();
        down[i] -= eps;
        let fd = (softmax_loss(&up, target, 1.5).0 - softmax_loss(&down, target, 1.5).0)
            / (2.0 * eps as f64);
        assert!(
            (fd as f32 - g[i]).abs() < 1e-3,
            "output {i}: gradient {} vs central difference {fd}",
            g[i]
        );
    }
    // Adding a constant to a population changes nothing (the argmax readout's invariance).
    let shifted: Vec<f32> = out.iter().map(|v| v + 3.0).collect();
    let (a, b) = (
        softmax_loss(&out, target, 1.5).0,
        softmax_loss(&shifted, target, 1.5).0,
    );
    assert!((a - b).abs() < 1e-5, "{a} vs {b}");
}

#[test]
fn only_dynapcnn_if_chains_tune_through_the_chip_rule() {
    let net = model("ball-dynapcnn");
    let e = ChipRuleTrainer::new(&net, &chip::load("loihi2").unwrap(), 8).unwrap_err();
    assert!(e.to_string().contains("DynapCNN"), "{e}");
    let e = ChipRuleTrainer::new(&model("ball-loihi2"), &chip::load("speck2f").unwrap(), 8)
        .unwrap_err();
    assert!(!e.to_string().is_empty());
}
