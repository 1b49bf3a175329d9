//! What a user runs, end to end through the library call behind `neurochip run`
//! ([`simulate_streamed`] over a [`FrameSource`]): the shipped rally recording framed into
//! each model's inputs and run on the mapper's placement, on speck2f, loihi2 (the ball
//! network with integer weights that fire) and akd1000; beside it, in the same sitting, the
//! engine bench's DynapCNN frame on its own (issue 15: `run` from the rally should cost at
//! most twice that a frame); `.npy` frame loading; and one 3 x 224 x 224 uint8 image through
//! AkidaNet 0.5/224 on the akd1000's mapped layout, on one thread (issue 9: under 50 ms).
//!
//! Each rally group splits its run into its parts on the same frames: `frames_only` (the
//! recording decoded and cut), `engine_only` (those frames, already cut, through the engine
//! `run` builds: the mapper's layout, carried state, no report) and `engine_and_report`
//! (the same with the report summed as `run` sums it). The rally frames of the DynapCNN
//! ball network carry about 6x the synaptic events of the engine bench's frame, so
//! `engine_only` is the like-for-like reference for `run_from_rally`.
//!
//! `cargo bench --bench run`
//!
//! With `NEUROCHIP_DUMP_RALLY_FRAMES=DIR` set, each rally group also writes the frames it
//! runs to `DIR/GROUP.npy` (uint8, N x 64 x 64): `scripts/sinabs_frame_bench.py --frames
//! DIR/run_speck2f_ball.npy` runs sinabs on exactly these frames. For example
//! `NEUROCHIP_DUMP_RALLY_FRAMES=/tmp cargo bench --bench run -- run_speck2f_ball/frames_only`.

use std::path::Path;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use neurochip::engine::{Engine, Layout, RunOptions, Stimulus};
use neurochip::experiment::{
    default_gt, load_chip, load_model, load_truth, run_engine, simulate_streamed, FrameSource,
    SimOptions, DEFAULT_TRACE,
};
use neurochip::map::InputSource;
use neurochip::model::Network;

#[path = "../tests/it/nets.rs"]
mod nets;

/// `run --chip CHIP --frames FRAMES` of `net` from the rally (its ground truth steering the
/// ROI and scoring the answers), every inference's report dropped as `run` does.
fn rally(c: &mut Criterion, name: &str, chip: &str, net: Network, frames: usize) {
    let chip = load_chip(chip).unwrap();
    let input = Path::new(DEFAULT_TRACE);
    let gt = default_gt(input, &None);
    let truth = gt.as_deref().map(load_truth).transpose().unwrap();
    let o = SimOptions::default();
    let run = || {
        let mut src = FrameSource::open(
            input,
            gt.as_deref(),
            frames,
            net.input,
            InputSource::Host,
            1,
        )
        .unwrap();
        simulate_streamed(
            &chip,
            &net,
            &mut src,
            truth.as_ref(),
            &o,
            false,
            &mut |_| Ok(()),
        )
        .unwrap()
    };
    let r = run().report.expect("the network maps");
    eprintln!(
        "{name}: {} inferences of {} step(s), {} synops, {} spikes, {:.3} us simulated",
        r.inferences_run, r.steps, r.synops, r.spikes, r.latency_us
    );
    let mut g = c.benchmark_group(name);
    g.warm_up_time(Duration::from_secs(1));
    g.measurement_time(Duration::from_secs(3));
    g.sample_size(10);
    // Per frame: the time / frames is what one inference costs a user.
    g.throughput(Throughput::Elements(r.inferences_run as u64));
    g.bench_function("run_from_rally", |b| b.iter(run));
    // The framing alone: the recording decoded and cut, nothing simulated.
    let cut = || {
        FrameSource::open(
            input,
            gt.as_deref(),
            frames,
            net.input,
            InputSource::Host,
            1,
        )
        .unwrap()
        .drain()
        .unwrap()
    };
    g.bench_function("frames_only", |b| b.iter(|| cut().len()));
    // The same frames, cut once beforehand, through the engine `run` builds.
    let inputs = cut();
    if let Some(dir) = std::env::var_os("NEUROCHIP_DUMP_RALLY_FRAMES") {
        dump_frames(&Path::new(&dir).join(format!("{name}.npy")), &inputs);
    }
    let eng = run_engine(&chip, &net, &o)
        .unwrap()
        .expect("the network maps");
    let stimuli: Vec<Stimulus<'_>> = inputs.iter().map(|i| Stimulus::Repeat(&i.frame)).collect();
    let engine_only = || {
        let mut carry = None;
        let mut synops = 0;
        for (i, &st) in stimuli.iter().enumerate() {
            let origin = i as u64 * eng.span(st);
            let (r, c) = if eng.carries_state() {
                let (r, c) = eng
                    .simulate_recorded(st, false, &[], i as u64, origin, carry.as_ref(), false)
                    .unwrap();
                (r, Some(c))
            } else {
                (eng.simulate_traced(st, false, &[]).unwrap(), None)
            };
            synops += r.stats.layers.iter().map(|l| l.counts.synops).sum::<u64>();
            carry = c;
        }
        synops
    };
    // The split is only honest if the parts do the run's work: the same synaptic events.
    assert_eq!(
        engine_only(),
        r.synops,
        "{name}: engine_only runs other work than run"
    );
    g.bench_function("engine_only", |b| b.iter(engine_only));
    g.bench_function("engine_and_report", |b| {
        b.iter(|| {
            let mut run = eng.stream(&[]);
            let n = run.push(&stimuli).unwrap().len();
            (n, run.finish(Vec::new()).synops)
        })
    });
    g.finish();
}

/// Writes `inputs` (single-channel frames of 0/1 pixels, as the rally's ROI frames are) as
/// a uint8 `.npy` for the sinabs script.
fn dump_frames(path: &Path, inputs: &[neurochip::experiment::Input]) {
    let f = &inputs[0].frame;
    if f.shape.c != 1 || f.shape.h != f.shape.w {
        return;
    }
    let mut w = neurochip::trace::framing::NpyWriter::create(path, f.shape.h as u16).unwrap();
    for i in inputs {
        let px: Vec<u8> = i.frame.data.iter().map(|&v| v.min(255) as u8).collect();
        w.push(&px).unwrap();
    }
    w.finish().unwrap();
    eprintln!("wrote {} frames to {}", inputs.len(), path.display());
}

/// The engine bench's DynapCNN case (`benches/engine.rs`, `dynapcnn_ball_frame`): the
/// reference the rally run is held against, measured in the same sitting.
fn engine_frame(c: &mut Criterion) {
    let chip = load_chip("speck2f").unwrap();
    let net = nets::ball_dynapcnn_w(1, (-0.3, 0.6), (-0.5, 0.55));
    let layout = Layout::sequential(&chip, &net).unwrap();
    let eng = Engine::new(&chip, &net, &layout, &RunOptions::default()).unwrap();
    let frame = nets::ball_frame(30.0, 34.0);
    let mut g = c.benchmark_group("engine_reference");
    g.warm_up_time(Duration::from_secs(1));
    g.measurement_time(Duration::from_secs(3));
    g.sample_size(10);
    g.throughput(Throughput::Elements(1));
    g.bench_function("dynapcnn_ball_frame", |b| {
        b.iter(|| eng.simulate(std::hint::black_box(&frame), false).unwrap())
    });
    g.finish();
}

/// A `.npy` of `n` 64 x 64 frames of `descr` values (`|u1` or `<f4`), each with a few
/// hundred pixels set.
fn npy(path: &Path, n: usize, descr: &str) {
    let size = if descr == "|u1" { 1 } else { 4 };
    let mut h = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': ({n}, 64, 64), }}");
    while (10 + h.len() + 1) % 64 != 0 {
        h.push(' ');
    }
    h.push('\n');
    let mut b = b"\x93NUMPY\x01\x00".to_vec();
    b.extend((h.len() as u16).to_le_bytes());
    b.extend(h.as_bytes());
    b.reserve(n * 4096 * size);
    for i in 0..n * 4096 {
        let v = u8::from((i * 2_654_435_761) % 17 == 0);
        if size == 1 {
            b.push(v);
        } else {
            b.extend(f32::from(v).to_le_bytes());
        }
    }
    std::fs::write(path, b).unwrap();
}

fn npy_loading(c: &mut Criterion) {
    let dir = std::env::temp_dir().join(format!("neurochip-bench-run-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let net = load_model(Path::new("models/ball-dynapcnn-trained.toml")).unwrap();
    let n = 2000;
    let mut g = c.benchmark_group("npy_frames");
    g.warm_up_time(Duration::from_secs(1));
    g.measurement_time(Duration::from_secs(3));
    g.sample_size(10);
    g.throughput(Throughput::Elements(n as u64));
    for descr in ["|u1", "<f4"] {
        let p = dir.join(format!("f{}.npy", &descr[1..]));
        npy(&p, n, descr);
        g.bench_function(format!("load_2000_{}", &descr[1..]), |b| {
            b.iter(|| {
                FrameSource::open(&p, None, usize::MAX, net.input, InputSource::Host, 1)
                    .unwrap()
                    .drain()
                    .unwrap()
                    .len()
            })
        });
    }
    g.finish();
    let _ = std::fs::remove_dir_all(&dir);
}

/// A `.npy` of one `c x h x w` uint8 image whose pixels spread over 0..=255 (a hash of the
/// index, as the zoo tests' input: a real image's shape and value range, not its content).
fn image_npy(path: &Path, c: usize, h: usize, w: usize) {
    let mut head =
        format!("{{'descr': '|u1', 'fortran_order': False, 'shape': ({c}, {h}, {w}), }}");
    while (10 + head.len() + 1) % 64 != 0 {
        head.push(' ');
    }
    head.push('\n');
    let mut b = b"\x93NUMPY\x01\x00".to_vec();
    b.extend((head.len() as u16).to_le_bytes());
    b.extend(head.as_bytes());
    b.extend((0..c * h * w).map(|i| ((i * 2_654_435_761) >> 24) as u8));
    std::fs::write(path, b).unwrap();
}

/// `run --chip akd1000 --model models/zoo/akidanet-0.5-224.toml --input image.npy` for one
/// frame: the library call behind `run` (the `.npy` read, the mapping, the engine built on
/// the mapper's layout, one inference), on a one-thread pool; and the engine's inference
/// alone, to tell the set-up from the simulation.
fn akidanet_frame(c: &mut Criterion) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let chip = load_chip("akd1000").unwrap();
    let net = load_model(&root.join("models/zoo/akidanet-0.5-224.toml")).unwrap();
    let dir = std::env::temp_dir().join(format!("neurochip-bench-akida-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let input = dir.join("image.npy");
    image_npy(&input, 3, 224, 224);
    let o = SimOptions::default();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let run = || {
        let mut src = FrameSource::open(&input, None, 1, net.input, InputSource::Host, 1).unwrap();
        simulate_streamed(&chip, &net, &mut src, None, &o, false, &mut |_| Ok(())).unwrap()
    };
    let r = pool
        .install(run)
        .report
        .expect("AkidaNet 0.5/224 maps on the akd1000");
    eprintln!(
        "akidanet-0.5-224: {} synops, {} spikes, {} NP clocks",
        r.synops,
        r.spikes,
        r.latency_cycles.unwrap_or(0)
    );
    let mut g = c.benchmark_group("run_akd1000_akidanet_0.5_224");
    g.warm_up_time(Duration::from_secs(1));
    g.measurement_time(Duration::from_secs(3));
    g.sample_size(10);
    g.throughput(Throughput::Elements(1));
    g.bench_function("one_frame_one_thread", |b| b.iter(|| pool.install(run)));
    let placement = neurochip::map::map(&chip, &net, &neurochip::map::MapOptions::default());
    let layout = neurochip::experiment::layout_of(&chip, &net, &placement).unwrap();
    let opts = RunOptions {
        steps: neurochip::experiment::default_steps(&chip),
        ..RunOptions::default()
    };
    let eng = Engine::new(&chip, &net, &layout, &opts).unwrap();
    let frame = FrameSource::open(&input, None, 1, net.input, InputSource::Host, 1)
        .unwrap()
        .drain()
        .unwrap()
        .remove(0)
        .frame;
    g.bench_function("engine_inference_only", |b| {
        b.iter(|| pool.install(|| eng.simulate(std::hint::black_box(&frame), false).unwrap()))
    });
    g.finish();
    let _ = std::fs::remove_dir_all(&dir);
}

fn benches(c: &mut Criterion) {
    engine_frame(c);
    akidanet_frame(c);
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dynapcnn = load_model(&root.join("models/ball-dynapcnn-trained.toml")).unwrap();
    rally(c, "run_speck2f_ball", "speck2f", dynapcnn, 200);
    // Integer weights that fire (the engine bench's Loihi 2 case), on the mapper's layout.
    let loihi = nets::ball_loihi2_w(1, [(-6, 14), (-8, 8), (-3, 4), (-12, 24)]);
    rally(c, "run_loihi2_ball", "loihi2", loihi, 10);
    let akida = load_model(&root.join("models/ball-akida.toml")).unwrap();
    rally(c, "run_akd1000_ball", "akd1000", akida, 100);
    npy_loading(c);
}

criterion_group!(run, benches);
criterion_main!(run);
