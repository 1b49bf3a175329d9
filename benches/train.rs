//! Training throughput: one epoch of the DynapCNN ball detector, one of its chip-rule stage
//! (the chip's rule over 8 presentations forward), one of the Akida
//! detector's quantisation-aware training, over 512 sparse 64 x 64 frames (about 120 set
//! pixels each, like a 1 ms ROI frame of the rally), and one of the Loihi 2 detector's
//! backpropagation through its 20 steps over the first 128 of them; batch 32, with shifts.
//! Reported in samples per second.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use neurochip::train::akida::AkidaTrainer;
use neurochip::train::chip_rule::ChipRuleTrainer;
use neurochip::train::loihi::LoihiTrainer;
use neurochip::train::{Sample, TrainConfig, Trainer};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[path = "../tests/it/nets.rs"]
mod nets;

fn samples(n: usize) -> Vec<Sample> {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    (0..n)
        .map(|_| {
            let (cx, cy) = (
                rng.random_range(20.0..44.0f32),
                rng.random_range(20.0..44.0f32),
            );
            let mut input = vec![0f32; 64 * 64];
            for _ in 0..120 {
                let x = (cx + rng.random_range(-4.0..4.0f32)) as usize;
                let y = (cy + rng.random_range(-4.0..4.0f32)) as usize;
                input[y * 64 + x] = 1.0;
            }
            Sample {
                input,
                target: [cx, cy],
            }
        })
        .collect()
}

fn train(c: &mut Criterion) {
    let net = nets::ball_dynapcnn(1);
    let data = samples(512);
    let cfg = TrainConfig {
        epochs: 1,
        ..TrainConfig::default()
    };
    let mut g = c.benchmark_group("train_ball_dynapcnn");
    g.throughput(Throughput::Elements(data.len() as u64));
    g.sample_size(10);
    g.bench_function("epoch_512", |b| {
        b.iter(|| {
            let mut t = Trainer::new(&net).unwrap();
            t.fit(&data, &[], &cfg, |_| {}).unwrap()
        })
    });
    g.finish();
    let akida = neurochip::model::load(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/ball-akida.toml"),
    )
    .unwrap();
    let mut g = c.benchmark_group("train_ball_akida");
    g.throughput(Throughput::Elements(data.len() as u64));
    g.sample_size(10);
    g.bench_function("epoch_512", |b| {
        b.iter(|| {
            let mut t = AkidaTrainer::new(&akida).unwrap();
            t.fit(&data, &[], &cfg, |_| {}).unwrap()
        })
    });
    g.finish();
    // The chip-rule stage: the chip's rule over the paper's 8 presentations forward, from
    // the shipped sinabs-trained weights (a network that fires as trained ones do).
    let trained = neurochip::model::load(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/ball-dynapcnn-trained.toml"),
    )
    .unwrap();
    let speck = neurochip::chip::load("speck2f").unwrap();
    let mut g = c.benchmark_group("train_ball_dynapcnn_chip_rule");
    g.throughput(Throughput::Elements(data.len() as u64));
    g.sample_size(10);
    g.bench_function("epoch_512", |b| {
        b.iter(|| {
            let mut t = ChipRuleTrainer::new(&trained, &speck, 8).unwrap();
            t.fit(&data, &[], &cfg, |_| {}).unwrap()
        })
    });
    g.finish();
    let loihi = neurochip::model::load(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/ball-loihi2.toml"),
    )
    .unwrap();
    let few = &data[..128];
    let mut g = c.benchmark_group("train_ball_loihi2");
    g.throughput(Throughput::Elements(few.len() as u64));
    g.sample_size(10);
    g.bench_function("epoch_128", |b| {
        b.iter(|| {
            let mut t = LoihiTrainer::new(&loihi, 20).unwrap();
            t.fit(few, &[], &cfg, |_| {}).unwrap()
        })
    });
    g.finish();
}

criterion_group!(benches, train);
criterion_main!(benches);
