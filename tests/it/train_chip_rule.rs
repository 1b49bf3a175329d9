//! The DynapCNN chip-rule stage of `train`: its forward pass against the engine's chip rule
//! (every layer's spikes and the output, over the paper's 8 presentations, on rally frames
//! and on the trained weights), that it lowers its loss and is identical for any thread
//! count, the softmax loss's gradient, and its refusals.

use std::path::{Path, PathBuf};

use neurochip::chip;
use neurochip::engine::{Engine, Frame, Layout, RunOptions, Stimulus};
use neurochip::experiment::training_samples;
use neurochip::model::Network;
use neurochip::model::{Neuron, Op, Padding, PoolKind, Shape};
use neurochip::trace::synth::{self, SynthConfig};
use neurochip::train::chip_rule::{softmax_loss, ChipLoss, ChipRuleTrainer};
use neurochip::train::{Sample, TrainConfig, Trainer};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::common::{root, tempdir};
use super::nets::{conv, layer, linear, msif, network, pool};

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
    let run = |threads: usize, loss: ChipLoss, w: f32| {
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
                chip_rule_sinabs_weight: w,
                ..TrainConfig::default()
            };
            let (stats, best) = t.fit(&train, &val, &cfg, |_| {}).unwrap();
            (t.params().to_vec(), stats, best)
        })
    };
    let mut softmax_params = Vec::new();
    // The chip rule's loss alone (both losses), and jointly with the sinabs stage's.
    for (loss, w) in [
        (ChipLoss::Mse, 0.0),
        (ChipLoss::Softmax, 0.0),
        (ChipLoss::Softmax, 2.0),
    ] {
        let (p1, stats, best) = run(1, loss, w);
        assert_eq!(stats.len(), 4, "epoch 0 and three epochs");
        assert!(stats[0].loss.is_none());
        let l: Vec<f64> = stats[1..].iter().map(|s| s.loss.unwrap()).collect();
        assert!(l[2] < l[0], "{loss:?} {w}: loss did not fall: {l:?}");
        // The score is the chip rule's error alone, or with the sinabs loss the larger of
        // the two rules' errors; the kept epoch has the lowest, epoch 0 included.
        for s in &stats {
            let (c, b) = (s.val_error_px.unwrap(), s.val_sinabs_error_px.unwrap());
            let want = if w > 0.0 { c.max(b) } else { c };
            assert_eq!(s.val_score_px, Some(want), "{loss:?} {w}: {s:?}");
        }
        let v: Vec<f64> = stats.iter().map(|s| s.val_score_px.unwrap()).collect();
        let min = v.iter().cloned().fold(f64::INFINITY, f64::min);
        assert_eq!(v[best], min, "{loss:?} {w}: kept epoch {best} of {v:?}");
        // The kept parameters are that epoch's: their errors are its figures.
        let mut tr = Trainer::new(&net).unwrap();
        tr.params_mut().copy_from_slice(&p1);
        let mut kept = net.clone();
        tr.store(&mut kept);
        let t = ChipRuleTrainer::new(&kept, &chip, 8).unwrap();
        let hw = t.hw().unwrap();
        let (c, b) = (
            t.chip_error(&hw, &val).0,
            t.sinabs_error(&hw, &val).unwrap().0,
        );
        assert_eq!(c, stats[best].val_error_px.unwrap());
        assert_eq!(b, stats[best].val_sinabs_error_px.unwrap());
        let (p3, _, _) = run(3, loss, w);
        assert!(
            p1.iter().zip(&p3).all(|(a, b)| a.to_bits() == b.to_bits()),
            "{loss:?} {w}: weights differ between 1 and 3 threads"
        );
        if loss == ChipLoss::Softmax {
            softmax_params.push(p1);
        }
    }
    // The sinabs term moves the weights.
    assert_ne!(softmax_params[0], softmax_params[1]);
}

/// conv 2 3x3 s2 -> IF -> conv 2 3x3 -> IF -> avg pool 2 -> flatten -> linear 4 -> IF, with
/// positive weights: on inputs of 50 to 200 events every pre-activation stays above zero,
/// where the sinabs stage's surrogate (1 / threshold) is the floor's mean slope, and the
/// counts run to tens of thousands and more, so that each floor's rounding is small and
/// central differences over steps of many spikes check its gradient (the synops test's
/// network in train.rs, with the inputs and the first threshold 100 times larger so that
/// the chip can quantise it, a threshold of 1e-4 quantising to 0; and the output's
/// threshold 1, not 100: the MSE loss, unlike the synops term, sees the output's floor).
fn positive_net() -> Network {
    let layers = vec![
        layer("a", conv(2, 3, 2, Padding::Explicit([1, 1])), msif(1e-2)),
        layer("b", conv(2, 3, 1, Padding::Explicit([1, 1])), msif(1.0)),
        layer(
            "p",
            pool(PoolKind::Avg, 2, Padding::Explicit([0, 0])),
            Neuron::None,
        ),
        layer("f", Op::Flatten, Neuron::None),
        layer("l", linear(4), msif(1.0)),
    ];
    network("pos", Shape::new(1, 9, 9), layers, 4, |_, r| {
        r.random_range(0.1..0.5)
    })
}

/// The joint loss of the chip-rule stage (`chip_rule_sinabs_weight` W): the chip rule's
/// loss and gradient plus W times the sinabs stage's, term by term; and the part W adds
/// against central differences. The chip rule's own part has no derivative to compare
/// with: its forward pass is integer (quantised weights, spike counts), piecewise constant
/// in the weights, and the stage's gradient for it is the straight-through surrogate (its
/// forward pass is checked against the engine above, its descent by the fit test).
#[test]
fn the_joint_loss_adds_w_times_the_sinabs_stages_and_matches_central_differences() {
    let net = positive_net();
    let chip = chip::load("speck2f").unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let s = Sample {
        input: (0..81).map(|_| rng.random_range(50.0..200.0)).collect(),
        target: [0.5, 1.5],
    };
    let w = 0.25f32;
    let off = TrainConfig::default();
    let on = TrainConfig {
        chip_rule_sinabs_weight: w,
        ..TrainConfig::default()
    };
    let joint = |net: &Network, cfg: &TrainConfig| {
        let mut t = ChipRuleTrainer::new(net, &chip, 2).unwrap();
        t.set_loss(ChipLoss::Softmax);
        let hw = t.hw().unwrap();
        t.loss_and_gradient(&hw, &s, cfg)
    };
    let (l0, g0) = joint(&net, &off);
    let (lw, gw) = joint(&net, &on);
    let (ls, gs) = Trainer::new(&net).unwrap().gradient(&s, &off);
    assert!(l0 > 0.0 && ls > 0.0, "{l0} {ls}");
    assert!(g0.iter().any(|&v| v != 0.0) && gs.iter().any(|&v| v != 0.0));
    assert_eq!(lw, l0 + w as f64 * ls);
    for i in 0..gw.len() {
        assert_eq!(gw[i].to_bits(), (g0[i] + w * gs[i]).to_bits(), "param {i}");
    }
    // The joint loss minus the chip rule's alone, at perturbed weights: the chip rule's
    // part is the same integer forward pass in both, so the difference is W times the
    // sinabs stage's loss there.
    let added = |i: usize, v: f32| {
        let mut t = Trainer::new(&net).unwrap();
        t.params_mut()[i] = v;
        let mut n = net.clone();
        t.store(&mut n);
        joint(&n, &on).0 - joint(&n, &off).0
    };
    let g: Vec<f32> = gw.iter().zip(&g0).map(|(a, b)| a - b).collect();
    let scale = g.iter().fold(0f32, |m, v| m.max(v.abs()));
    let p0 = Trainer::new(&net).unwrap().params().to_vec();
    // Each activation is linear in one weight while every pre-activation stays positive, so
    // the step can be large: it stays inside the weights' range (0.1..0.5).
    let eps = 0.05f32;
    let mut nonzero = 0;
    for (i, &gi) in g.iter().enumerate() {
        let fd = ((added(i, p0[i] + eps) - added(i, p0[i] - eps)) / (2.0 * eps as f64)) as f32;
        assert!(
            (fd - gi).abs() <= 0.02 * fd.abs() + 1e-4 * scale,
            "param {i}: joint gradient's sinabs part {gi} vs central difference {fd}"
        );
        nonzero += (fd != 0.0) as usize;
    }
    assert!(
        nonzero > g.len() / 2,
        "{nonzero} of {} move the loss",
        g.len()
    );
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
